"""How one process joins the bus (`BusConfig`), and the Zenoh configuration that stands for it.

The embedded default is peer mode on loopback, multicast scouting off, no router, gossip only
between directly connected peers; `BusConfig.hub` / `BusConfig.member` / `BusConfig.joining`
are the three ways to start (docs/bus.md).
"""

from __future__ import annotations

import json
import re
import socket
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import zenoh

from coperc.comm import keys
from coperc.comm.bus_errors import BusError

__all__ = ["BusConfig", "free_port"]

_MODES = ("peer", "client")
_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on `host` right now (another process may still take it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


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
        if not isinstance(self.run_id, str) or not keys.RUN_ID.fullmatch(self.run_id):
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
        """This config as JSON (for a child process: `from_json`)."""
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> BusConfig:
        """The config `to_json` wrote (checked again)."""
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
