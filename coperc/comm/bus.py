"""The Zenoh transport: a thin, typed wrapper over eclipse-zenoh that moves bytes.

It knows nothing of arrays or torch: callers make and read the bytes with `coperc.comm.wire`.
What it adds to plain Zenoh (docs/bus.md has the full story):

- `BusConfig` (`coperc.comm.bus_config`): a run id and the endpoints; the embedded default is
  peer mode on loopback, multicast scouting off, no router, gossip only between directly
  connected peers.
- `coperc.comm.keys`: every key expression of a run (`coperc/<run_id>/...`), so nobody formats them.
- `Bus`: publishers (reliable, congestion control BLOCK), subscriptions that drop (and count)
  samples over `max_message_bytes` before copying them, liveliness tokens and events, and
  `wait_for_subscribers` so the first frame is not lost.
- Timing: every put carries a 20-byte Zenoh *attachment* (`coperc.comm.auth.STAMP`: magic,
  per-publisher sequence number, send wall time); every received sample records its receive
  wall and monotonic time. One-way latency = receive wall time - send wall time (meaningful when
  both ends share a clock, i.e. one machine). The wire header is untouched.
- Authentication (`coperc.comm.auth`): a `Bus` given a run secret appends a 32-byte keyed
  BLAKE2b tag over the key expression, the stamp and the payload to every put's attachment, and
  its subscriptions drop (and count in `stats.unauthenticated`) every sample without a valid
  tag, before anyone sees it. Liveliness tokens carry no payload and are not authenticated
  (docs/security.md).

Callbacks run on a Zenoh thread: they must be quick and must not call the bus; use the
bounded queue of a `Subscription` (`get(timeout)`) to do real work on your own thread.
"""

from __future__ import annotations

import itertools
import re
import threading
import time
from collections.abc import Callable
from typing import Protocol

import zenoh

from coperc.comm import keys
from coperc.comm.auth import authentic, stamp_of
from coperc.comm.bus_config import BusConfig
from coperc.comm.bus_errors import BusError, BusTimeout
from coperc.comm.pubsub import LivenessEvent, Publisher, Received, Subscription

__all__ = ["Bus", "DEFAULT_MAX_MESSAGE_BYTES"]

DEFAULT_MAX_MESSAGE_BYTES = 64 << 20
"""Default receive cap: 64 MiB (30 candidates of 3 x 256 x 256 float32 are 23.6 MB)."""


class _Declared(Protocol):
    """A Zenoh subscriber or liveliness token: something a subscription undeclares on close."""

    def undeclare(self) -> None: ...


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
        for reply in self._session.liveliness().get(keys.subscriber_tokens(self.run_id), timeout=timeout):
            sample = reply.ok
            if sample is None:
                continue
            try:
                token, expr = keys.parse_subscriber_token(str(sample.key_expr))
                if zenoh.KeyExpr(expr).intersects(key):
                    found.add(token)
            except (keys.BadKey, zenoh.ZError):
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
        cap, secret = self.max_message_bytes, self.secret

        def on_sample(sample: zenoh.Sample) -> None:
            now, mono = time.time(), time.monotonic()
            payload = sample.payload
            n = len(payload)  # no copy
            if n > cap:
                sub.count("oversized")
                return
            key, data = str(sample.key_expr), payload.to_bytes()
            attachment = None if sample.attachment is None else sample.attachment.to_bytes()
            if secret is not None and not authentic(secret, key, attachment, data):
                sub.count("unauthenticated")
                return
            seq, sent = stamp_of(attachment)
            sub.deliver(Received(key, data, now, mono, seq, sent), callback, n)

        try:
            zsub = self._session.declare_subscriber(key_expr, on_sample)
        except zenoh.ZError as exc:
            raise BusError(f"cannot subscribe to {key_expr!r}: {exc}") from None
        token = None
        if announce:
            name = f"{self.zid}_{next(self._token_ids)}"
            token = self._session.liveliness().declare_token(keys.subscriber_token(self.run_id, name, key_expr))
        return self._register(sub, token, zsub)

    def _register(self, sub: Subscription, *declared: _Declared | None) -> Subscription:
        """Keep `sub` (for the bus's totals and `close`); closing it undeclares `declared` in order."""
        def undeclare() -> None:
            for thing in declared:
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
            except keys.BadKey:
                return
            sub.deliver(LivenessEvent(r, a, sample.kind == zenoh.SampleKind.PUT, time.monotonic()), callback)

        zsub = self._session.liveliness().declare_subscriber(sub.key_expr, on_sample, history=history)
        return self._register(sub, zsub)

    def alive_agents(self, role: str = "*", timeout: float = 1.0) -> set[tuple[str, str]]:
        """(role, id) of every agent of this run whose token is alive now (a liveliness query)."""
        self._check_open()
        found = set()
        for reply in self._session.liveliness().get(keys.alive(self.run_id, role), timeout=timeout):
            if reply.ok is not None:
                try:
                    _, r, a = keys.parse_alive(str(reply.ok.key_expr))
                except keys.BadKey:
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
