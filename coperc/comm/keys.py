"""Every key expression of a run, and the names of its bandwidth levels: the one owner of both.

Every process of a run builds the keys it publishes and subscribes to here, and every receiver
parses a key it was handed here, so a key shape is written once (docs/bus.md lists them):

    coperc/<run>/world                                 world state, one message per frame
    coperc/<run>/payload/<vehicle>/<kind>/<level>      one bandwidth level's payload message
    coperc/<run>/results/vehicle/<slot>                a vehicle's report of each finished frame
    coperc/<run>/results/progress                      the ego's progress, and where the report is
    coperc/<run>/control/ack | control/end             the ego's acknowledgements, the world's end
    coperc/<run>/alive/<role>/<id>                     liveliness tokens
    coperc/<run>/sub/<token>/<hex key expression>      the token of each Bus subscription

Parts are checked when a key is built: letters, digits, '_', '-' or '.', never '/' or a Zenoh
wildcard, so no caller can build a key that reaches outside its place. A part left at "*" is a
wildcard, to subscribe with.

Use the module as the namespace: `from coperc.comm import keys`, then `keys.world(run)`.
"""

from __future__ import annotations

import binascii
import re

from coperc.errors import CopercError

__all__ = ["BadKey", "ROOT", "RUN_ID", "OWN_LEVEL", "run", "everything", "world", "payload", "parse_payload",
           "results", "vehicle_report", "progress", "control", "ack", "end", "alive", "parse_alive",
           "subscriber_token", "subscriber_tokens", "parse_subscriber_token", "level_name", "level_index"]

ROOT = "coperc"
RUN_ID = re.compile(r"[A-Za-z0-9_-]{1,16}")
"""What a run id may be: 1 to 16 characters of [A-Za-z0-9_-] (one key part, never a wildcard)."""
_PART = re.compile(r"[A-Za-z0-9_.-]+")
_LEVEL_INDEX = re.compile(r"L(0|[1-9][0-9]*)")

OWN_LEVEL = "own"
"""The level of what the ego's own vehicle sends at full precision (the on-board link, outside
the simulated channel)."""


class BadKey(CopercError, ValueError):
    """A key part that cannot be put in a key, or a key that is not of the shape expected.

    `code` is the reason a receiver counts the drop under, as for `WireError` and `ProtocolError`.
    """

    code: str = "bad_key"


def _part(value: object, what: str) -> str:
    # An enum (a PayloadKind) stands for its lower-case name.
    text = value.name.lower() if hasattr(value, "name") and not isinstance(value, str) else str(value)
    if not _PART.fullmatch(text):
        raise BadKey(f"{what} {value!r} must be letters, digits, '_', '-' or '.', no '/' or wildcards")
    return text


def _wildcard_or_part(value: object, what: str) -> str:
    return "*" if value == "*" else _part(value, what)


def _run(run_id: str) -> str:
    if not isinstance(run_id, str) or not RUN_ID.fullmatch(run_id):
        raise BadKey(f"run_id {run_id!r} must be 1 to 16 characters of [A-Za-z0-9_-]")
    return run_id


# --- the run and its world ---------------------------------------------------------------------

def run(run_id: str) -> str:
    """coperc/<run>"""
    return f"{ROOT}/{_run(run_id)}"


def everything(run_id: str) -> str:
    """coperc/<run>/** : what an outside observer subscribes to."""
    return f"{run(run_id)}/**"


def world(run_id: str) -> str:
    """coperc/<run>/world : world state, one message per simulated frame."""
    return f"{run(run_id)}/world"


# --- payloads ----------------------------------------------------------------------------------

def payload(run_id: str, vehicle_id: int | str = "*", kind: object = "*", level: str = "*") -> str:
    """coperc/<run>/payload/<vehicle>/<kind>/<level>: one bandwidth level's message of one vehicle;
    kind a PayloadKind or its lower-case name, level a `level_name` or OWN_LEVEL. A part left
    at "*" is a wildcard (to subscribe)."""
    vid = _wildcard_or_part(vehicle_id, "vehicle id")
    k = _wildcard_or_part(kind, "payload kind")
    lvl = _wildcard_or_part(level, "level")
    return f"{run(run_id)}/payload/{vid}/{k}/{lvl}"


def parse_payload(key: str) -> tuple[int, str, str]:
    """(vehicle id, kind name, level) of a payload key; BadKey if it is not one."""
    parts = str(key).split("/")
    # ASCII digits only: str.isdigit() also takes '²', which int() refuses.
    if (len(parts) != 6 or parts[0] != ROOT or parts[2] != "payload"
            or not (parts[3].isascii() and parts[3].isdigit())):
        raise BadKey(f"not a payload key: {key!r}")
    try:
        vehicle = int(parts[3])
    except ValueError:  # more digits than int() converts
        raise BadKey(f"not a payload key: {key!r}") from None
    return vehicle, parts[4], parts[5]


def level_name(index: int) -> str:
    """The key part of bandwidth level `index` of a run's sweep: "L3"."""
    return f"L{index}"


def level_index(name: str) -> int:
    """The bandwidth level index a `level_name` stands for ("L3": 3); BadKey for anything else
    (OWN_LEVEL included: it is not a level of the sweep)."""
    match = _LEVEL_INDEX.fullmatch(name) if isinstance(name, str) else None
    if match is None:
        raise BadKey(f"{name!r} is not a bandwidth level name L<index>")
    return int(match.group(1))


# --- results and control -----------------------------------------------------------------------

def results(run_id: str, *parts: object) -> str:
    """coperc/<run>/results/<parts...> (no parts: results/** to subscribe)."""
    tail = "/".join(_part(p, "results part") for p in parts) or "**"
    return f"{run(run_id)}/results/{tail}"


def vehicle_report(run_id: str, slot: int | str = "*") -> str:
    """coperc/<run>/results/vehicle/<slot>: where vehicle slot `slot` reports each finished frame
    (slot "*": every slot's, to subscribe)."""
    return f"{run(run_id)}/results/vehicle/{_wildcard_or_part(slot, 'vehicle slot')}"


def progress(run_id: str) -> str:
    """Where the ego reports progress and, at the end, where the report is."""
    return results(run_id, "progress")


def control(run_id: str, *parts: object) -> str:
    """coperc/<run>/control/<parts...> (no parts: control/** to subscribe)."""
    tail = "/".join(_part(p, "control part") for p in parts) or "**"
    return f"{run(run_id)}/control/{tail}"


def ack(run_id: str) -> str:
    """Where the ego acknowledges each finished frame (the world paces itself on it)."""
    return control(run_id, "ack")


def end(run_id: str) -> str:
    """Where the world says the last frame has been published."""
    return control(run_id, "end")


# --- liveliness ---------------------------------------------------------------------------------

def alive(run_id: str, role: str = "*", agent_id: int | str = "*") -> str:
    """coperc/<run>/alive/<role>/<id> : liveliness tokens (wildcards by default)."""
    return f"{run(run_id)}/alive/{_wildcard_or_part(role, 'role')}/{_wildcard_or_part(agent_id, 'agent id')}"


def parse_alive(key: str) -> tuple[str, str, str]:
    """(run, role, id) of a liveliness key; BadKey if it is not one."""
    p = str(key).split("/")
    if len(p) != 5 or p[0] != ROOT or p[2] != "alive":
        raise BadKey(f"{key!r} is not a liveliness key coperc/<run>/alive/<role>/<id>")
    return p[1], p[3], p[4]


def subscriber_token(run_id: str, token: str, key_expr: str) -> str:
    """coperc/<run>/sub/<token>/<hex of the subscribed key expression>: announces a Bus
    subscription, so a publisher can count subscribers (wait_for_subscribers, count > 1)."""
    return f"{run(run_id)}/sub/{_part(token, 'token')}/{binascii.hexlify(key_expr.encode()).decode()}"


def subscriber_tokens(run_id: str) -> str:
    """coperc/<run>/sub/** : every subscriber token of the run (to query)."""
    return f"{run(run_id)}/sub/**"


def parse_subscriber_token(key: str) -> tuple[str, str]:
    """(token, subscribed key expression) of a `subscriber_token` key; BadKey if it is not one."""
    p = str(key).split("/")
    if len(p) != 5 or p[0] != ROOT or p[2] != "sub":
        raise BadKey(f"{key!r} is not a subscriber token coperc/<run>/sub/<token>/<hex key expr>")
    try:
        return p[3], binascii.unhexlify(p[4]).decode()
    except ValueError:  # not hex, or not UTF-8
        raise BadKey(f"{key!r} is not a subscriber token: its key expression is not hex of UTF-8") from None
