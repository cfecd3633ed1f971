"""The errors of the bus (`coperc.comm.bus` and the modules it is made of)."""

from __future__ import annotations

from coperc.errors import CopercError


class BusError(CopercError, RuntimeError):
    """The bus cannot do what was asked (bad config, endpoint in use or unreachable, closed)."""


class BusTimeout(BusError, TimeoutError):
    """A wait on the bus ran out of time."""
