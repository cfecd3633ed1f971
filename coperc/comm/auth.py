"""The attachment of every put: a timing stamp and, on a bus with a run secret, an authentication tag.

Every put carries a 20-byte Zenoh attachment (`STAMP`: magic, per-publisher sequence number,
send wall time), so that a receiver measures one-way latency without touching the wire header.
A bus given the run's secret appends a 32-byte keyed BLAKE2b tag over the key expression, the
stamp and the payload; its subscriptions drop every sample without a valid tag (docs/security.md).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import struct
import time

from coperc.comm.bus_errors import BusError

__all__ = ["STAMP", "TAG_BYTES", "SECRET_ENV", "new_secret", "secret_from_env", "auth_tag", "make_attachment",
           "stamp_of", "authentic"]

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


def make_attachment(secret: bytes | None, key: str, seq: int, payload: bytes | bytearray) -> bytes:
    """The attachment of put number `seq` of `payload` on `key`: the stamp (sent now), then the
    tag when there is a secret."""
    header = STAMP.pack(_STAMP_MAGIC, seq, time.time())
    return header + (auth_tag(secret, key, header, payload) if secret is not None else b"")


def stamp_of(attachment: bytes | None) -> tuple[int | None, float | None]:
    """(sequence number, send time) of a received attachment, (None, None) if it has no stamp."""
    if attachment is None or len(attachment) < STAMP.size:
        return None, None
    magic, seq, sent = STAMP.unpack(attachment[:STAMP.size])
    return (seq, sent) if magic == _STAMP_MAGIC else (None, None)


def authentic(secret: bytes, key: str, attachment: bytes | None, payload: bytes) -> bool:
    """Whether a received attachment is a stamp and a valid tag of `secret` over key and payload."""
    if attachment is None or len(attachment) != STAMP.size + TAG_BYTES:
        return False
    stamp, tag = attachment[:STAMP.size], attachment[STAMP.size:]
    return hmac.compare_digest(tag, auth_tag(secret, key, stamp, payload))
