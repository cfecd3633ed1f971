"""The bus wire format: a fixed 96-byte little-endian header followed by a codec body.

Nothing here unpickles or evaluates: a message is plain numbers and array bytes, and
`decode_message` checks every field, size and checksum before it allocates or returns
anything. A bad message raises `WireError`, whose `code` (one of `ERROR_CODES`) lets the
receiver count drops by cause. The byte layout is documented in docs/wire-format.md.
"""

from __future__ import annotations

import enum
import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from coperc.comm.codecs import CodecError, CodecSpec, body_size_bounds, decode
from coperc.errors import CopercError

MAGIC = b"CPRC"
VERSION = 2
RUN_ID_BYTES = 16
MAX_DIMS = 4
MAX_ELEMENTS = 1 << 25
"""Default cap on decoded elements (128 MiB of float32): 30 candidates of 3 x 256 x 256 fit."""

HEADER = struct.Struct("<4sH6B16s3I4d4I2I")
"""magic, version, kind, dtype, value codec, codec flags, ndim, reserved, run, sender, frame,
body length, capture time, x, y, yaw, shape[4], body CRC32, header CRC32."""
HEADER_SIZE = HEADER.size
_CRC_OFFSET = HEADER_SIZE - 4  # the header CRC covers every header byte before it

ERROR_CODES = ("truncated", "bad_magic", "bad_version", "bad_header_checksum", "wrong_run", "bad_enum",
               "bad_field", "bad_shape", "wrong_shape", "wrong_dtype", "too_large", "bad_length",
               "checksum_mismatch", "bad_body", "bad_values")


class PayloadKind(enum.IntEnum):
    """What a message carries; the numbers are the wire codes."""

    CANDIDATES = 1  # N x 3 x H x W confidence maps, one per sample
    CONFIDENCE = 2  # 3 x H x W fused confidence map
    FEATURES = 3  # C x h x w BEV features, any range


class DType(enum.IntEnum):
    """The dtype of the decoded array; the numbers are the wire codes."""

    FLOAT32 = 1
    FLOAT16 = 2


_NUMPY_DTYPE = {DType.FLOAT32: np.dtype(np.float32), DType.FLOAT16: np.dtype(np.float16)}
# Confidences may overshoot [0, 1] by the rounding of a codec, never by more.
_CONFIDENCE_SLACK = 1e-3


class WireError(CopercError, ValueError):
    """A message that must be dropped; `code` is a short reason from ERROR_CODES."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(detail)
        self.code = code


@dataclass(frozen=True, eq=False)
class Message:
    """A validated message; `array` is decoded and has `shape`."""

    run: str
    sender: int
    frame: int
    capture_time: float
    pose: tuple[float, float, float]
    kind: PayloadKind
    codec: CodecSpec
    shape: tuple[int, ...]
    array: np.ndarray
    wire_bytes: int


def _run_bytes(run: str) -> bytes:
    raw = run.encode("utf-8")
    if not raw or len(raw) > RUN_ID_BYTES or b"\0" in raw:
        raise ValueError(f"run id {run!r} must be 1 to {RUN_ID_BYTES} UTF-8 bytes without NUL")
    return raw.ljust(RUN_ID_BYTES, b"\0")


def check_shape(kind: PayloadKind, shape: Sequence[int]) -> tuple[int, ...]:
    """Return `shape` as a tuple if it suits `kind`, else raise WireError('bad_shape')."""
    shape = tuple(int(d) for d in shape)
    if not 1 <= len(shape) <= MAX_DIMS or any(not 1 <= d <= 0xFFFFFFFF for d in shape):
        raise WireError("bad_shape", f"shape {shape} needs 1 to {MAX_DIMS} dimensions of 1 to 2^32-1")
    ok = {PayloadKind.CANDIDATES: len(shape) == 4 and shape[1] == 3,
          PayloadKind.CONFIDENCE: len(shape) == 3 and shape[0] == 3,
          PayloadKind.FEATURES: len(shape) == 3}[kind]
    if not ok:
        expected = {PayloadKind.CANDIDATES: "N x 3 x H x W", PayloadKind.CONFIDENCE: "3 x H x W",
                    PayloadKind.FEATURES: "C x h x w"}[kind]
        raise WireError("bad_shape", f"{kind.name.lower()} must be {expected}, got {shape}")
    return shape


@dataclass(frozen=True)
class PayloadLimits:
    """The exact payloads one run carries, derived from its scenario and model: a receiver that
    passes them to `decode_message` refuses anything else from the header alone, before a body
    byte is read, so that no small message can make it allocate more than the run's own
    payloads take.

    grid: (H, W) of the BEV maps; max_candidates: the most candidates a vehicle sends (the
    scenario's samples; a tight budget sends fewer); features: (C, h, w) of the model's BEV
    features, None when the run sends none; dtypes: the decoded dtypes senders use.
    """

    grid: tuple[int, int]
    max_candidates: int
    features: tuple[int, int, int] | None = None
    dtypes: frozenset[DType] = frozenset({DType.FLOAT32})

    def expected(self, kind: PayloadKind) -> str:
        """The shape(s) this run's `kind` payloads have, in words."""
        h, w = self.grid
        if kind is PayloadKind.CONFIDENCE:
            return f"3 x {h} x {w}"
        if kind is PayloadKind.CANDIDATES:
            return f"1..{self.max_candidates} x 3 x {h} x {w}"
        return "none" if self.features is None else " x ".join(map(str, self.features))

    def check(self, kind: PayloadKind, shape: tuple[int, ...], dtype: DType = DType.FLOAT32) -> None:
        """Raise WireError('wrong_shape' or 'wrong_dtype') unless this run sends such a payload."""
        h, w = self.grid
        if kind is PayloadKind.CONFIDENCE:
            ok = shape == (3, h, w)
        elif kind is PayloadKind.CANDIDATES:
            ok = len(shape) == 4 and 1 <= shape[0] <= self.max_candidates and shape[1:] == (3, h, w)
        else:
            ok = self.features is not None and shape == tuple(self.features)
        if not ok:
            raise WireError("wrong_shape", f"{kind.name.lower()} of shape {shape}; this run's are "
                                           f"{self.expected(kind)}")
        if dtype not in self.dtypes:
            raise WireError("wrong_dtype", f"{kind.name.lower()} decodes to {dtype.name.lower()}; this run "
                                           f"sends {sorted(d.name.lower() for d in self.dtypes)}")

    @property
    def max_elements(self) -> int:
        """The most elements any payload of the run has."""
        h, w = self.grid
        return max(3 * h * w * self.max_candidates, math.prod(self.features) if self.features else 0)


def _check_body_length(codec: CodecSpec, shape: tuple[int, ...], n: int) -> None:
    lo, hi = body_size_bounds(codec, shape)
    if not lo <= n <= hi:
        want = f"{lo}" if lo == hi else f"{lo} to {hi}"
        raise WireError("bad_length", f"{codec} body for shape {shape} must be {want} bytes, header says {n}")


def encode_message(*, run: str, sender: int, frame: int, capture_time: float,
                   pose: tuple[float, float, float], kind: PayloadKind, codec: CodecSpec,
                   shape: Sequence[int], body: bytes, dtype: DType = DType.FLOAT32) -> bytes:
    """Header + body bytes for one message; refuses (WireError) what decode_message would."""
    shape = check_shape(PayloadKind(kind), shape)
    if not (0 <= sender <= 0xFFFFFFFF and 0 <= frame <= 0xFFFFFFFF):
        raise WireError("bad_field", f"sender {sender} and frame {frame} must fit in 32 bits unsigned")
    values = (capture_time, *pose)
    if len(pose) != 3 or not all(math.isfinite(v) for v in values):
        raise WireError("bad_field", f"capture time {capture_time} and pose {pose} (x, y, yaw) "
                                     "must be finite")
    _check_body_length(codec, shape, len(body))
    head = HEADER.pack(MAGIC, VERSION, int(kind), int(DType(dtype)), int(codec.value), codec.flags,
                       len(shape), 0, _run_bytes(run), sender, frame, len(body), *map(float, values),
                       *shape, *(0,) * (MAX_DIMS - len(shape)), zlib.crc32(body), 0)
    return head[:_CRC_OFFSET] + struct.pack("<I", zlib.crc32(head[:_CRC_OFFSET])) + bytes(body)


def decode_message(data: bytes | bytearray | memoryview, *, expected_run: str, max_body_bytes: int,
                   max_elements: int = MAX_ELEMENTS, limits: PayloadLimits | None = None) -> Message:
    """Validate and decode one message; raise WireError (with `.code`) if it must be dropped.

    Checks, in order: header length, magic, version, header checksum, run, enums, shape
    (against the kind, against the run's exact `limits` when given, and at most `max_elements`
    decoded elements), body byte count (at most
    `max_body_bytes`, within the codec's bounds for the shape, equal to what arrived), body
    checksum, the body's own structure, and finally that values are finite (and confidences
    within [0, 1] give or take codec rounding). Nothing larger than these caps is allocated.
    """
    view = memoryview(data).cast("B")
    if len(view) < HEADER_SIZE:
        raise WireError("truncated", f"truncated header: {len(view)} of {HEADER_SIZE} bytes")
    (magic, version, kind, dtype, value, flags, ndim, reserved, run, sender, frame, body_len,
     capture_time, x, y, yaw, *rest) = HEADER.unpack_from(view)
    dims, body_crc, header_crc = rest[:MAX_DIMS], rest[MAX_DIMS], rest[MAX_DIMS + 1]
    if magic != MAGIC:
        raise WireError("bad_magic", f"magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise WireError("bad_version", f"version {version}, this reader knows {VERSION}")
    if zlib.crc32(view[:_CRC_OFFSET]) != header_crc:
        raise WireError("bad_header_checksum", "header checksum mismatch")
    if run != _run_bytes(expected_run):
        got = run.rstrip(b"\0")
        raise WireError("wrong_run", f"run {got!r}, expected {expected_run!r}")
    try:
        kind = PayloadKind(kind)
        dtype = DType(dtype)
        codec = CodecSpec.from_wire(value, flags)
    except ValueError as exc:  # CodecError is a ValueError too
        raise WireError("bad_enum", f"kind {kind}, dtype {dtype}, codec {value}/0x{flags:02x}: "
                                    f"{exc}") from None
    if reserved != 0:
        raise WireError("bad_field", f"reserved header byte is {reserved}, must be 0")
    if not 1 <= ndim <= MAX_DIMS or any(dims[ndim:]):
        raise WireError("bad_shape", f"ndim {ndim} with dims {dims}: unused dims must be 0")
    shape = check_shape(kind, dims[:ndim])
    if not all(math.isfinite(v) for v in (capture_time, x, y, yaw)):
        raise WireError("bad_field", "capture time and pose must be finite")
    if limits is not None:  # from the header alone: the body is neither read nor inflated
        limits.check(kind, shape, dtype)
    if math.prod(shape) > max_elements:
        raise WireError("too_large", f"shape {shape} has {math.prod(shape)} elements, cap {max_elements}")
    if body_len > max_body_bytes:
        raise WireError("too_large", f"body of {body_len} bytes, cap {max_body_bytes}")
    _check_body_length(codec, shape, body_len)
    arrived = len(view) - HEADER_SIZE
    if arrived < body_len:
        raise WireError("truncated", f"truncated body: {arrived} of {body_len} bytes")
    if arrived > body_len:
        raise WireError("bad_length", f"{arrived - body_len} bytes after the {body_len}-byte body")
    body = view[HEADER_SIZE:]
    if zlib.crc32(body) != body_crc:
        raise WireError("checksum_mismatch", "body checksum mismatch")
    try:
        array = decode(body, codec, shape, _NUMPY_DTYPE[dtype])
    except CodecError as exc:
        raise WireError("bad_body", str(exc)) from None
    if not np.isfinite(array).all():
        raise WireError("bad_values", "array has non-finite values")
    if kind is not PayloadKind.FEATURES and array.size and (
            array.min() < -_CONFIDENCE_SLACK or array.max() > 1 + _CONFIDENCE_SLACK):
        raise WireError("bad_values", f"{kind.name.lower()} values outside [0, 1]: "
                                      f"{float(array.min()):.4g} to {float(array.max()):.4g}")
    return Message(expected_run, sender, frame, capture_time, (x, y, yaw), kind, codec, shape, array,
                   len(view))
