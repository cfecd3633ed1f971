"""What the bus hands out: publishers, subscriptions, and the samples and events they deliver.

`Bus.publisher` and `Bus.subscribe` / `Bus.watch_liveliness` make these; nothing here opens a
Zenoh session.
"""

from __future__ import annotations

import itertools
import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import zenoh

from coperc.comm.auth import make_attachment
from coperc.comm.bus_errors import BusError

if TYPE_CHECKING:
    from coperc.comm.bus import Bus

__all__ = ["Received", "LivenessEvent", "SubscriptionStats", "Subscription", "Publisher"]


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
    """What one subscription accepted and dropped, by reason."""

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
    """A declared subscriber. Without a callback it owns a bounded queue: `get(timeout)`.

    Its stats are updated on Zenoh's threads, always under its lock (`count`).
    """

    def __init__(self, key_expr: str, maxsize: int, on_full: str) -> None:
        self.key_expr = key_expr
        self.stats = SubscriptionStats()
        self._queue: queue.Queue | None = queue.Queue(maxsize) if maxsize else None
        self._on_full = on_full
        self._lock = threading.Lock()
        self._undeclare: Callable[[], None] | None = None

    def count(self, stat: str, n: int = 1) -> None:
        """Add `n` to stats.<stat> (from a Zenoh thread: under the lock)."""
        with self._lock:
            setattr(self.stats, stat, getattr(self.stats, stat) + n)

    def deliver(self, item: Any, callback: Callable[[Any], object] | None, nbytes: int = 0) -> None:
        """Accept `item` (counted, with its `nbytes` payload bytes): queue it, or hand it to
        `callback`, whose exceptions are counted and swallowed so that Zenoh's thread lives on."""
        with self._lock:
            self.stats.received += 1
            self.stats.bytes += nbytes
        if callback is None:
            self._offer(item)
            return
        try:
            callback(item)
        except Exception:  # a callback must never take Zenoh's thread down
            self.count("callback_errors")

    def _offer(self, item: object) -> None:
        q = self._queue
        assert q is not None
        while True:
            try:
                q.put_nowait(item)
                return
            except queue.Full:
                self.count("dropped_full")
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
        """Undeclare the subscriber (idempotent)."""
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
            self._pub.put(payload, attachment=make_attachment(secret, self.key, seq, payload))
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
        """`Bus.wait_for_subscribers` for this publisher."""
        return self.bus.wait_for_subscribers(self, count, timeout)

    def close(self) -> None:
        """Undeclare the publisher (idempotent)."""
        pub, self._pub = self._pub, None
        if pub is not None:
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
