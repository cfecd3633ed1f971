"""A Zenoh router for runs spread over several machines, opened from the Python library itself.

Zenoh's `zenohd` binary does not come with `pip install eclipse-zenoh`, but a Python session
opened in router mode is a real router (the same Rust core), so `coperc router` gives every
machine with coperc installed one. Agents join it with `--connect tcp/HOST:PORT --client`
(README, "Several machines"). Multicast scouting stays off: only the endpoints given meet.

A Zenoh JSON5 config file (`zenoh_config`) is read first and the listen endpoints set on top,
so user/password authentication, TLS or access control (docs/security.md) are Zenoh's own
keys in that file.
"""

from __future__ import annotations

import json
import re
import threading
from collections.abc import Sequence
from pathlib import Path

import zenoh

from coperc.comm.bus_errors import BusError

DEFAULT_LISTEN = ("tcp/0.0.0.0:7447",)
_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+")


def router_config(listen: Sequence[str] = DEFAULT_LISTEN, zenoh_config: str | Path | None = None) -> zenoh.Config:
    """The zenoh.Config of a router listening on `listen`, on top of `zenoh_config` if given."""
    if not listen:
        raise BusError("a router needs at least one listen endpoint, e.g. tcp/0.0.0.0:7447")
    for endpoint in listen:
        if not _ENDPOINT.fullmatch(endpoint):
            raise BusError(f"listen endpoint {endpoint!r} must look like tcp/HOST:PORT (or tls/, quic/, ...)")
    if zenoh_config is not None:
        path = Path(zenoh_config)
        if not path.is_file():
            raise BusError(f"{path}: no such Zenoh config file")
        try:
            config = zenoh.Config.from_file(str(path))
        except Exception as err:  # zenoh raises its own ZError for any parse problem
            raise BusError(f"{path}: not a valid Zenoh config ({err})") from None
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps("router"))
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("listen/exit_on_failure", "true")
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


class Router:
    """An open Zenoh router; `close()` (or leaving the `with` block) stops it."""

    def __init__(self, listen: Sequence[str] = DEFAULT_LISTEN, zenoh_config: str | Path | None = None) -> None:
        try:
            self.session = zenoh.open(router_config(listen, zenoh_config))
        except BusError:
            raise
        except Exception as err:
            raise BusError(f"cannot open a Zenoh router on {', '.join(listen)} ({err})") from None
        self.listen = tuple(listen)

    def close(self) -> None:
        """Stop routing; clients connected through it lose each other."""
        self.session.close()

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve(listen: Sequence[str] = DEFAULT_LISTEN, zenoh_config: str | Path | None = None,
          stop: threading.Event | None = None) -> None:
    """Open a router and keep it until `stop` is set (or KeyboardInterrupt)."""
    stop = stop or threading.Event()
    with Router(listen, zenoh_config) as router:
        print(f"coperc router: listening on {', '.join(router.listen)} (Ctrl-C stops it)", flush=True)
        while not stop.wait(0.5):
            pass
