"""The Zenoh transport: a thin, typed wrapper over eclipse-zenoh that moves bytes.

It knows nothing of arrays or torch: callers make and read the bytes with `coperc.comm.wire`.
What it adds to plain Zenoh (docs/bus.md has the full story):

- `BusConfig`: a run id and the endpoints; the embedded default is peer mode on loopback,
  multicast scouting off, no router, gossip only between directly connected peers;
  `BusConfig.hub` / `BusConfig.member` / `BusConfig.joining` are the three ways to start.
- `keys`: every key expression of a run (`coperc/<run_id>/...`), so nobody formats them.
- `Bus`: publishers (reliable, congestion control BLOCK), subscriptions that drop (and count)
  samples over `max_message_bytes` before copying them, liveliness tokens and events, and
  `wait_for_subscribers` so the first frame is not lost.
- Timing: every put carries a 20-byte Zenoh *attachment* (`STAMP`: magic, per-publisher
  sequence number, send wall time); every received sample records its receive wall and
  monotonic time. One-way latency = receive wall time - send wall time (meaningful when both
  ends share a clock, i.e. one machine). The wire header is untouched.
- Authentication: a `Bus` given a run secret appends a 32-byte keyed BLAKE2b tag over the key
  expression, the stamp and the payload to every put's attachment, and its subscriptions drop
  (and count in `stats.unauthenticated`) every sample without a valid tag, before anyone sees
  it. Liveliness tokens carry no payload and are not authenticated (docs/security.md).

Callbacks run on a Zenoh thread: they must be quick and must not call the bus; use the
bounded queue of a `Subscription` (`get(timeout)`) to do real work on your own thread.
"""

from __future__ import annotations

import binascii
import hashlib
import hmac
import itertools
import os
import json
import queue
import re
import secrets
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass

import zenoh

__all__ = ["BusError", "BusTimeout", "BusConfig", "free_port", "keys", "Received", "LivenessEvent",
           "SubscriptionStats", "Subscription", "Publisher", "Bus", "STAMP", "DEFAULT_MAX_MESSAGE_BYTES",
           "SECRET_ENV", "new_secret", "secret_from_env", "auth_tag"]

_NAME = re.compile(r"[A-Za-z0-9_-]{1,16}")
_PART = re.compile(r"[A-Za-z0-9_.-]+")
_MODES = ("peer", "client")
_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+")

DEFAULT_MAX_MESSAGE_BYTES = 64 << 20
"""Default receive cap: 64 MiB (30 candidates of 3 x 256 x 256 float32 are 23.6 MB)."""

STAMP = struct.Struct("<4sQd")
"""The attachment of every put: b"CPT1", publisher sequence number (from 0), send time.time()."""
_STAMP_MAGIC = b"CPT1"
TAG_BYTES = 32
"""Length of the authentication tag that follows STAMP in the attachment of an authenticated put."""
SECRET_ENV = "COPERC_RUN_SECRET"
"""Environment variable holding a run's secret in hex: `coperc run` sets it for its agents."""


def new_secret() -> bytes:
    """A fresh 32-byte run secret."""
    return secrets.token_bytes(32)


def secret_from_env(environ: dict[str, str] | None = None) -> bytes | None:
    """The run secret in $COPERC_RUN_SECRET (hex), None if unset; BusError if it is not 16 to 64 hex bytes."""
    text = (os.environ if environ is None else environ).get(SECRET_ENV)
    if not text:
        return None
    try:
        secret = bytes.fromhex(text.strip())
    except ValueError:
        raise BusError(f"${SECRET_ENV} must be hexadecimal") from None
    if not 16 <= len(secret) <= 64:
        raise BusError(f"${SECRET_ENV} must hold 16 to 64 bytes (32 to 128 hex digits), got {len(secret)}")
    return secret


def auth_tag(secret: bytes, key: str, stamp: bytes, payload: bytes | bytearray | memoryview) -> bytes:
    """Keyed BLAKE2b (a MAC by construction, faster than HMAC-SHA256) over key, stamp and payload."""
    mac = hashlib.blake2b(key=secret, digest_size=TAG_BYTES, person=b"coperc-bus-v1")
    mac.update(key.encode())
    mac.update(b"\0")
    mac.update(stamp)
    mac.update(payload)
    return mac.digest()


class BusError(RuntimeError):
    """The bus cannot do what was asked (bad config, endpoint in use or unreachable, closed)."""


class BusTimeout(BusError, TimeoutError):
    """A wait on the bus ran out of time."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on `host` right now (another process may still take it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


# --- configuration ----------------------------------------------------------------------------

@dataclass(frozen=True)
class BusConfig:
    """How one process joins the bus. Picklable and JSON-able, to hand to child processes.

    `listen` / `connect` are Zenoh endpoints such as "tcp/127.0.0.1:7447". The default
    (peer mode, listening on a random loopback port, connecting nowhere) is a lone peer; use the
    constructors below to build processes that find each other.
    """

    run_id: str
    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    connect: tuple[str, ...] = ()
    connect_timeout_s: float = 10.0
    """How long opening waits for the connect endpoints (retrying) before BusError."""
    gossip: bool = True
    """Peers tell their direct neighbours about each other (multihop off), so members that all
    connect to one hub also link to each other directly. Multicast scouting is always off."""
    lease_ms: int = 10000
    """A peer that stops answering (without closing its socket) is dropped after this long."""

    def __post_init__(self) -> None:
        if not isinstance(self.run_id, str) or not _NAME.fullmatch(self.run_id):
            raise BusError(f"run_id {self.run_id!r} must be 1 to 16 characters of [A-Za-z0-9_-]")
        if self.mode not in _MODES:
            raise BusError(f"mode {self.mode!r} must be one of {_MODES}")
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        for ep in self.listen + self.connect:
            if not isinstance(ep, str) or not _ENDPOINT.fullmatch(ep):
                raise BusError(f"endpoint {ep!r} must look like 'tcp/HOST:PORT'")
        if self.mode == "client" and self.listen:
            raise BusError("a client does not listen: give listen=() with mode 'client'")
        if self.mode == "client" and not self.connect:
            raise BusError("a client needs a connect endpoint (a Zenoh router or peer)")
        if not self.connect_timeout_s > 0 or not self.lease_ms >= 1000:
            raise BusError("connect_timeout_s must be > 0 and lease_ms >= 1000")

    @classmethod
    def hub(cls, run_id: str, port: int | None = None, host: str = "127.0.0.1") -> BusConfig:
        """The first process of a local run (the world agent): listens on tcp/host:port (a free
        port if None). Pass `config.hub_endpoint` to the others."""
        return cls(run_id, listen=(f"tcp/{host}:{port or free_port(host)}",))

    @classmethod
    def member(cls, run_id: str, hub_endpoint: str) -> BusConfig:
        """Any other process of a local run: a peer that connects to the hub and listens on a
        random loopback port (so gossip can link members directly)."""
        return cls(run_id, listen=("tcp/127.0.0.1:0",), connect=(hub_endpoint,))

    @classmethod
    def joining(cls, run_id: str, endpoint: str, mode: str = "client",
                listen: Sequence[str] = ()) -> BusConfig:
        """Join an existing Zenoh router (or any peer) at `endpoint`, e.g. `--connect
        tcp/10.0.0.5:7447`. Client mode by default (the router routes everything); in peer mode
        give `listen` on an interface the other machines can reach."""
        return cls(run_id, mode=mode, listen=tuple(listen) if mode == "peer" else (),
                   connect=(endpoint,))

    @property
    def hub_endpoint(self) -> str:
        """The endpoint others connect to: the first listen endpoint (must have a real port)."""
        if not self.listen or self.listen[0].endswith(":0"):
            raise BusError("this config has no fixed listen endpoint to connect to")
        return self.listen[0]

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> BusConfig:
        return cls(**json.loads(text))

    def zenoh_config(self) -> zenoh.Config:
        """The zenoh.Config this stands for (everything else at Zenoh's defaults)."""
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.connect:
            c.insert_json5("connect/timeout_ms", str(int(self.connect_timeout_s * 1000)))
            c.insert_json5("connect/exit_on_failure", "true")
        if self.listen:
            c.insert_json5("listen/exit_on_failure", "true")
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip))
        c.insert_json5("scouting/gossip/multihop", "false")
        c.insert_json5("transport/link/tx/lease", str(self.lease_ms))
        return c


# --- key expressions --------------------------------------------------------------------------

def _part(value: object, what: str) -> str:
    text = value.name.lower() if hasattr(value, "name") and not isinstance(value, str) else str(value)
    if not _PART.fullmatch(text):
        raise BusError(f"{what} {value!r} must be letters, digits, '_', '-' or '.', no '/' or wildcards")
    return text


def _run(run_id: str) -> str:
    if not isinstance(run_id, str) or not _NAME.fullmatch(run_id):
        raise BusError(f"run_id {run_id!r} must be 1 to 16 characters of [A-Za-z0-9_-]")
    return run_id


class keys:  # noqa: N801 - a namespace of functions: keys.world(run), keys.payload(run, 3, kind)
    """Every key expression of a run. Parts are checked: no '/', '*', '$', '#' or '?'."""

    ROOT = "coperc"

    @staticmethod
    def run(run_id: str) -> str:
        """coperc/<run>"""
        return f"coperc/{_run(run_id)}"

    @staticmethod
    def everything(run_id: str) -> str:
        """coperc/<run>/** : what an outside observer subscribes to."""
        return f"{keys.run(run_id)}/**"

    @staticmethod
    def world(run_id: str) -> str:
        """coperc/<run>/world : world state, one message per simulated frame."""
        return f"{keys.run(run_id)}/world"

    @staticmethod
    def payload(run_id: str, vehicle_id: int | str = "*", kind: object = "*") -> str:
        """coperc/<run>/payload/<vehicle_id>/<kind>; kind a PayloadKind or its lower-case name.
        Leave vehicle_id or kind out for a wildcard (to subscribe)."""
        vid = "*" if vehicle_id == "*" else _part(vehicle_id, "vehicle id")
        k = "*" if kind == "*" else _part(kind, "payload kind")
        return f"{keys.run(run_id)}/payload/{vid}/{k}"

    @staticmethod
    def results(run_id: str, *parts: object) -> str:
        """coperc/<run>/results/<parts...> (no parts: results/** to subscribe)."""
        tail = "/".join(_part(p, "results part") for p in parts) or "**"
        return f"{keys.run(run_id)}/results/{tail}"

    @staticmethod
    def control(run_id: str, *parts: object) -> str:
        """coperc/<run>/control/<parts...> (no parts: control/** to subscribe)."""
        tail = "/".join(_part(p, "control part") for p in parts) or "**"
        return f"{keys.run(run_id)}/control/{tail}"

    @staticmethod
    def alive(run_id: str, role: str = "*", agent_id: int | str = "*") -> str:
        """coperc/<run>/alive/<role>/<id> : liveliness tokens (wildcards by default)."""
        r = "*" if role == "*" else _part(role, "role")
        a = "*" if agent_id == "*" else _part(agent_id, "agent id")
        return f"{keys.run(run_id)}/alive/{r}/{a}"

    @staticmethod
    def subscriber_token(run_id: str, token: str, key_expr: str) -> str:
        """coperc/<run>/sub/<token>/<hex of the subscribed key expression>: announces a Bus
        subscription, so a publisher can count subscribers (wait_for_subscribers, count > 1)."""
        return f"{keys.run(run_id)}/sub/{_part(token, 'token')}/{binascii.hexlify(key_expr.encode()).decode()}"

    @staticmethod
    def parse_payload(key: str) -> tuple[str, str, str]:
        """(run, vehicle_id, kind) of a payload key; BusError if it is not one."""
        p = str(key).split("/")
        if len(p) != 5 or p[0] != "coperc" or p[2] != "payload":
            raise BusError(f"{key!r} is not a payload key coperc/<run>/payload/<vehicle>/<kind>")
        return p[1], p[3], p[4]

    @staticmethod
    def parse_alive(key: str) -> tuple[str, str, str]:
        """(run, role, id) of a liveliness key; BusError if it is not one."""
        p = str(key).split("/")
        if len(p) != 5 or p[0] != "coperc" or p[2] != "alive":
            raise BusError(f"{key!r} is not a liveliness key coperc/<run>/alive/<role>/<id>")
        return p[1], p[3], p[4]


# --- received things --------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Received:
    """One sample as it arrived: the bytes, when, and the sender's stamp if it had one."""

    key: str
    payload: bytes
    recv_time: float
    """time.time() in the receive callback."""
    recv_monotonic: float
    """time.monotonic() in the receive callback."""
    seq: int | None = None
    """The publisher's sequence number (from STAMP), None if the sender did not stamp."""
    send_time: float | None = None
    """The sender's time.time() just before put (from STAMP)."""

    @property
    def latency_s(self) -> float | None:
        """recv_time - send_time: one-way transport latency when both ends share a clock."""
        return None if self.send_time is None else self.recv_time - self.send_time


@dataclass(frozen=True)
class LivenessEvent:
    """An agent's token appeared (alive=True) or went away (alive=False: closed or died)."""

    role: str
    agent_id: str
    alive: bool
    time: float  # time.monotonic() when seen


@dataclass
class SubscriptionStats:
    received: int = 0
    """Samples accepted (queued or handed to the callback)."""
    oversized: int = 0
    """Samples larger than max_message_bytes, dropped without copying."""
    dropped_full: int = 0
    """Samples dropped because the queue was full."""
    callback_errors: int = 0
    """Exceptions raised by the user callback (swallowed: a callback must never kill Zenoh)."""
    bytes: int = 0
    """Payload bytes accepted."""
    unauthenticated: int = 0
    """Samples without a valid authentication tag on a bus that has a run secret, dropped."""


class Subscription:
    """A declared subscriber. Without a callback it owns a bounded queue: `get(timeout)`."""

    def __init__(self, key_expr: str, maxsize: int, on_full: str) -> None:
        self.key_expr = key_expr
        self.stats = SubscriptionStats()
        self._queue: queue.Queue | None = queue.Queue(maxsize) if maxsize else None
        self._on_full = on_full
        self._lock = threading.Lock()
        self._undeclare: Callable[[], None] | None = None

    def _offer(self, item: object) -> None:
        q = self._queue
        assert q is not None
        while True:
            try:
                q.put_nowait(item)
                return
            except queue.Full:
                with self._lock:
                    self.stats.dropped_full += 1
                if self._on_full == "drop_newest":
                    return
                try:  # drop_oldest: make room and retry
                    q.get_nowait()
                except queue.Empty:
                    pass

    def get(self, timeout: float | None = None):
        """The next item (Received, or LivenessEvent for a liveliness subscription), or None
        after `timeout` seconds (None: wait for ever)."""
        if self._queue is None:
            raise BusError(f"subscription to {self.key_expr} has a callback, not a queue")
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self) -> list:
        """Everything queued now, without waiting."""
        out = []
        while self._queue is not None:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return out

    def __iter__(self) -> Iterator:
        while (item := self.get()) is not None:
            yield item

    def close(self) -> None:
        undeclare, self._undeclare = self._undeclare, None
        if undeclare is not None:
            undeclare()


class Publisher:
    """A declared publisher on one key: reliable, congestion control BLOCK, stamped puts."""

    def __init__(self, bus: Bus, key: str, zpub: zenoh.Publisher) -> None:
        self.bus, self.key, self._pub = bus, key, zpub
        self._seq = itertools.count()
        self.sent = 0
        self.sent_bytes = 0

    def put(self, data: bytes | bytearray | memoryview, *, stamp: bool = True) -> int:
        """Publish `data`; returns its sequence number. Blocks while Zenoh's queue is full."""
        self.bus._check_open()
        seq = next(self._seq)
        payload = bytes(data) if isinstance(data, memoryview) else data
        secret = self.bus.secret
        if stamp or secret is not None:
            header = STAMP.pack(_STAMP_MAGIC, seq, time.time())
            tag = auth_tag(secret, self.key, header, payload) if secret is not None else b""
            self._pub.put(payload, attachment=header + tag)
        else:
            self._pub.put(payload)
        self.sent += 1
        self.sent_bytes += len(payload)
        return seq

    @property
    def matching(self) -> bool:
        """Whether Zenoh knows at least one subscriber matching this key."""
        status = self._pub.matching_status  # a MatchingStatus in eclipse-zenoh 1.10 (stub says bool)
        return status if isinstance(status, bool) else bool(status.matching)

    def wait_for_subscribers(self, count: int = 1, timeout: float = 10.0) -> int:
        return self.bus.wait_for_subscribers(self, count, timeout)

    def close(self) -> None:
        pub, self._pub = self._pub, None
        if pub is not None:
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass


def _stamp_of(attachment: bytes | None) -> tuple[int | None, float | None]:
    if attachment is None or len(attachment) < STAMP.size:
        return None, None
    magic, seq, sent = STAMP.unpack(attachment[:STAMP.size])
    return (seq, sent) if magic == _STAMP_MAGIC else (None, None)


def _authentic(secret: bytes, key: str, attachment: bytes | None, payload: bytes) -> bool:
    if attachment is None or len(attachment) != STAMP.size + TAG_BYTES:
        return False
    stamp, tag = attachment[:STAMP.size], attachment[STAMP.size:]
    return hmac.compare_digest(tag, auth_tag(secret, key, stamp, payload))


# --- the bus ----------------------------------------------------------------------------------

class Bus:
    """One Zenoh session for one process of a run. Use as a context manager.

    `max_message_bytes` caps every subscription of this bus: a larger sample is counted in
    `Subscription.stats.oversized` (and `Bus.oversized`) and dropped before its bytes are copied.
    `secret` (16 to 64 bytes, the run's, never sent on the bus): every put is tagged with it and
    every subscription drops samples whose tag is missing or wrong (`stats.unauthenticated`).
    """

    def __init__(self, config: BusConfig, *, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 secret: bytes | None = None) -> None:
        if not isinstance(config, BusConfig):
            raise BusError(f"expected a BusConfig, got {type(config).__name__}")
        if max_message_bytes < 1:
            raise BusError("max_message_bytes must be >= 1")
        if secret is not None and not 16 <= len(secret) <= 64:
            raise BusError(f"a run secret must be 16 to 64 bytes, got {len(secret)}")
        self.secret = None if secret is None else bytes(secret)
        self.config = config
        self.run_id = config.run_id
        self.max_message_bytes = int(max_message_bytes)
        self._lock = threading.Lock()
        self._closed = False
        self._publishers: dict[str, Publisher] = {}
        self._subscriptions: list[Subscription] = []
        self._tokens: list[zenoh.LivelinessToken] = []
        self._token_ids = itertools.count()
        try:
            self._session = zenoh.open(config.zenoh_config())
        except zenoh.ZError as exc:
            raise BusError(self._explain(exc)) from None

    def _explain(self, exc: Exception) -> str:
        text = re.sub(r" at /\S+?\.rs:\d+\.?", "", str(exc)).strip()
        c = self.config
        where = ""
        for ep in c.listen:
            host_port = ep.split("/", 1)[1]
            if host_port in text and ("listener" in text or "in use" in text.lower()):
                where = f"cannot listen on {ep} (address in use or not local)"
        for ep in c.connect:
            if ep in text or "connect" in text.lower():
                where = where or (f"cannot reach {ep} within {c.connect_timeout_s:g} s "
                                  "(nothing listening there, or a firewall)")
        where = where or f"cannot open a Zenoh session (listen {list(c.listen)}, connect {list(c.connect)})"
        return f"bus for run {c.run_id!r}: {where}: {text.splitlines()[0] if text else type(exc).__name__}"

    # lifecycle
    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise BusError(f"bus for run {self.run_id!r} is closed")

    def close(self) -> None:
        """Undeclare tokens, subscriptions and publishers, then close the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for tok in self._tokens:
            try:
                tok.undeclare()
            except zenoh.ZError:
                pass
        for sub in self._subscriptions:
            sub.close()
        for pub in self._publishers.values():
            pub.close()
        self._tokens.clear()
        self._subscriptions.clear()
        self._publishers.clear()
        self._session.close()

    @property
    def zid(self) -> str:
        return str(self._session.zid())

    def peers(self) -> list[str]:
        """Zenoh ids of the peers this session is directly linked to."""
        return [str(z) for z in self._session.info.peers_zid()]

    @property
    def oversized(self) -> int:
        """Oversized samples dropped over all subscriptions."""
        return sum(s.stats.oversized for s in self._subscriptions)

    @property
    def unauthenticated(self) -> int:
        """Samples without a valid tag dropped over all subscriptions (always 0 without a secret)."""
        return sum(s.stats.unauthenticated for s in self._subscriptions)

    # publishing
    def publisher(self, key: str) -> Publisher:
        """The publisher for `key` (declared once, then reused): reliable, BLOCK."""
        self._check_open()
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                try:
                    zpub = self._session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE)
                except zenoh.ZError as exc:
                    raise BusError(f"cannot publish on {key!r}: {exc}") from None
                pub = self._publishers[key] = Publisher(self, key, zpub)
        return pub

    def put(self, key: str, data: bytes | bytearray | memoryview, *, stamp: bool = True) -> int:
        """Publish `data` on `key` through its (cached) publisher; returns the sequence number."""
        return self.publisher(key).put(data, stamp=stamp)

    def wait_for_subscribers(self, publisher: Publisher | str, count: int = 1, timeout: float = 10.0) -> int:
        """Block until `count` subscribers match `publisher`; return how many are known.

        count == 1 uses Zenoh's matching status (any subscriber, coperc or not). For count > 1
        Zenoh only says yes/no, so it also counts the liveliness tokens that every `Bus.subscribe`
        declares under coperc/<run>/sub/ (third-party subscribers are not counted). Raises
        BusTimeout naming the key and what was seen.
        """
        pub = self.publisher(publisher) if isinstance(publisher, str) else publisher
        if count < 1:
            return 0
        deadline = time.monotonic() + timeout
        seen = 0
        while True:
            self._check_open()
            if pub.matching:
                seen = max(seen, 1)
                if count == 1:
                    return 1
                seen = self._count_announced(pub.key, min(0.5, max(0.05, deadline - time.monotonic())))
                if seen >= count:
                    return seen
            if time.monotonic() >= deadline:
                raise BusTimeout(f"run {self.run_id!r}: {seen} of {count} subscriber(s) for {pub.key!r} "
                                 f"after {timeout:g} s (is the receiving agent running and connected?)")
            time.sleep(0.01)

    def _count_announced(self, key: str, timeout: float) -> int:
        found = set()
        prefix = f"{keys.run(self.run_id)}/sub/"
        for reply in self._session.liveliness().get(f"{prefix}**", timeout=timeout):
            sample = reply.ok
            if sample is None:
                continue
            token, _, hexed = str(sample.key_expr)[len(prefix):].partition("/")
            try:
                expr = binascii.unhexlify(hexed).decode()
                if zenoh.KeyExpr(expr).intersects(key):
                    found.add(token)
            except (ValueError, zenoh.ZError):
                continue
        return len(found)

    # subscribing
    def subscribe(self, key_expr: str, callback: Callable[[Received], object] | None = None, *,
                  maxsize: int = 64, on_full: str = "drop_oldest", announce: bool = True) -> Subscription:
        """Receive samples on `key_expr` (wildcards allowed).

        With `callback`, it is called with each `Received` on a Zenoh thread (keep it short; do
        not call the bus from it). Without, samples go to a bounded queue of `maxsize`
        (`Subscription.get(timeout)`); when full, `on_full` "drop_oldest" (keep newest) or
        "drop_newest", counted in stats.dropped_full. Samples over `max_message_bytes` are
        counted in stats.oversized and dropped uncopied. `announce` declares the liveliness
        token that lets publishers count this subscriber.
        """
        self._check_open()
        if on_full not in ("drop_oldest", "drop_newest"):
            raise BusError(f"on_full {on_full!r} must be 'drop_oldest' or 'drop_newest'")
        if callback is None and maxsize < 1:
            raise BusError("a queued subscription needs maxsize >= 1")
        sub = Subscription(key_expr, 0 if callback is not None else maxsize, on_full)
        cap, stats, lock, secret = self.max_message_bytes, sub.stats, sub._lock, self.secret

        def on_sample(sample: zenoh.Sample) -> None:
            now, mono = time.time(), time.monotonic()
            payload = sample.payload
            n = len(payload)  # no copy
            if n > cap:
                with lock:
                    stats.oversized += 1
                return
            key, data = str(sample.key_expr), payload.to_bytes()
            attachment = None if sample.attachment is None else sample.attachment.to_bytes()
            if secret is not None and not _authentic(secret, key, attachment, data):
                with lock:
                    stats.unauthenticated += 1
                return
            seq, sent = _stamp_of(attachment)
            item = Received(key, data, now, mono, seq, sent)
            with lock:
                stats.received += 1
                stats.bytes += n
            if callback is None:
                sub._offer(item)
                return
            try:
                callback(item)
            except Exception:  # a callback must never take Zenoh's thread down
                with lock:
                    stats.callback_errors += 1

        try:
            zsub = self._session.declare_subscriber(key_expr, on_sample)
        except zenoh.ZError as exc:
            raise BusError(f"cannot subscribe to {key_expr!r}: {exc}") from None
        token = None
        if announce:
            name = f"{self.zid}_{next(self._token_ids)}"
            token = self._session.liveliness().declare_token(keys.subscriber_token(self.run_id, name, key_expr))

        def undeclare() -> None:
            for thing in (token, zsub):
                if thing is not None:
                    try:
                        thing.undeclare()
                    except zenoh.ZError:
                        pass
        sub._undeclare = undeclare
        with self._lock:
            self._subscriptions.append(sub)
        return sub

    # liveliness
    def declare_liveliness(self, role: str, agent_id: int | str) -> zenoh.LivelinessToken:
        """Declare coperc/<run>/alive/<role>/<id>; it goes away when this bus closes or dies."""
        self._check_open()
        token = self._session.liveliness().declare_token(keys.alive(self.run_id, role, agent_id))
        with self._lock:
            self._tokens.append(token)
        return token

    def watch_liveliness(self, callback: Callable[[LivenessEvent], object] | None = None, *,
                         role: str = "*", history: bool = True, maxsize: int = 1024) -> Subscription:
        """LivenessEvent(role, id, alive) for agents of this run appearing and going away.
        `history`: also report the tokens already alive. Queue or callback as in `subscribe`."""
        self._check_open()
        sub = Subscription(keys.alive(self.run_id, role), 0 if callback is not None else maxsize,
                           "drop_oldest")

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                _, r, a = keys.parse_alive(str(sample.key_expr))
            except BusError:
                return
            event = LivenessEvent(r, a, sample.kind == zenoh.SampleKind.PUT, time.monotonic())
            sub.stats.received += 1
            if callback is None:
                sub._offer(event)
                return
            try:
                callback(event)
            except Exception:
                sub.stats.callback_errors += 1

        zsub = self._session.liveliness().declare_subscriber(sub.key_expr, on_sample, history=history)

        def undeclare() -> None:
            try:
                zsub.undeclare()
            except zenoh.ZError:
                pass
        sub._undeclare = undeclare
        with self._lock:
            self._subscriptions.append(sub)
        return sub

    def alive_agents(self, role: str = "*", timeout: float = 1.0) -> set[tuple[str, str]]:
        """(role, id) of every agent of this run whose token is alive now (a liveliness query)."""
        self._check_open()
        found = set()
        for reply in self._session.liveliness().get(keys.alive(self.run_id, role), timeout=timeout):
            if reply.ok is not None:
                try:
                    _, r, a = keys.parse_alive(str(reply.ok.key_expr))
                except BusError:
                    continue
                found.add((r, a))
        return found

    def wait_for_agents(self, expected: set[tuple[str, str]] | int, *, role: str = "*",
                        timeout: float = 30.0) -> set[tuple[str, str]]:
        """Block until the given (role, id) agents (or that many agents of `role`) are alive."""
        deadline = time.monotonic() + timeout
        while True:
            alive = self.alive_agents(role, timeout=min(1.0, max(0.05, deadline - time.monotonic())))
            ok = len(alive) >= expected if isinstance(expected, int) else set(expected) <= alive
            if ok:
                return alive
            if time.monotonic() >= deadline:
                want = expected if isinstance(expected, int) else sorted(set(expected) - alive)
                raise BusTimeout(f"run {self.run_id!r}: agents not alive after {timeout:g} s: "
                                 f"waiting for {want}, alive {sorted(alive)}")
            time.sleep(0.05)
