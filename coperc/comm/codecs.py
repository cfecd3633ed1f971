"""Array codecs: how a float32 map becomes the body of a bus message and back.

A codec is a `CodecSpec`: a value codec (how each number is stored) plus two optional layers,
sparse cells (only the cells whose score exceeds a threshold are sent, Where2comm-style) and
zstd (Zstandard over the whole body, lossless). Everything a decoder needs beyond the message
header's shape (quantisation scales, the sparse fill value and cell indices) lives inside the
body, little-endian. Byte layouts are in docs/wire-format.md.

Zstandard at level 1 is the lossless layer because, on this project's payloads, it compresses
as small as zlib at level 6 (within 1 %) about ten times faster, and the vehicles fit every
payload to seven budgets a frame (benchmarks/bench_compress.py).

"Map" below means one 2-D slice over the last two axes: an array of shape (..., H, W) holds
prod(...) maps of H x W cells (a 1-D or 2-D array is one map). Per-channel quantisation keeps
one (min, scale) pair per map.

Error bounds, for a float32 input x (max abs error of one decoded element):
- float32: 0 (bit exact).
- float16: max(|x| 2^-11, 2^-25); values beyond +-65504 are refused.
- uint8 / uint4: scale/2 + max|x| 2^-23 with scale = (max - min) / 255 or / 15 over the tensor
  (per map for the _ch variants); the second term is float32 rounding of the result.
- sparse: the bound of its value codec on the cells sent; an unsent cell decodes to the fill.
- zstd: adds no error.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import zstandard

from coperc.errors import CopercError


class CodecError(CopercError, ValueError):
    """An array that cannot be encoded, or a body that does not decode."""


class ValueCodec(enum.IntEnum):
    """How each value is stored; the numbers are the wire codes."""

    FLOAT32 = 1
    FLOAT16 = 2
    UINT8 = 3
    UINT8_CH = 4
    UINT4 = 5
    UINT4_CH = 6


SPARSE_FLAG = 0x01
ZSTD_FLAG = 0x02
_KNOWN_FLAGS = SPARSE_FLAG | ZSTD_FLAG
ZSTD_LEVEL = 1

_LEVELS = {ValueCodec.UINT8: 255, ValueCodec.UINT8_CH: 255, ValueCodec.UINT4: 15, ValueCodec.UINT4_CH: 15}
_PER_CHANNEL = {ValueCodec.UINT8_CH, ValueCodec.UINT4_CH}
_FLOAT16_MAX = 65504.0


@dataclass(frozen=True)
class CodecSpec:
    """A value codec, optionally on sparse cells and/or under zstd."""

    value: ValueCodec
    sparse: bool = False
    zstd: bool = False

    @property
    def flags(self) -> int:
        """The codec-flags byte of the wire header."""
        return (SPARSE_FLAG if self.sparse else 0) | (ZSTD_FLAG if self.zstd else 0)

    @classmethod
    def from_wire(cls, value: int, flags: int) -> CodecSpec:
        """Build from the header's value-codec and flags bytes; unknown codes raise CodecError."""
        try:
            codec = ValueCodec(value)
        except ValueError:
            raise CodecError(f"unknown value codec {value}") from None
        if flags & ~_KNOWN_FLAGS:
            raise CodecError(f"unknown codec flags 0x{flags:02x}")
        return cls(codec, bool(flags & SPARSE_FLAG), bool(flags & ZSTD_FLAG))

    def __str__(self) -> str:
        return "+".join([self.value.name.lower()] + ["sparse"] * self.sparse + ["zstd"] * self.zstd)


# --- sizes -----------------------------------------------------------------------------------

_SPARSE_HEAD = struct.Struct("<IB3xf")  # cell count, index format, 3 reserved zero bytes, fill
_IDX_U16, _IDX_U32, _IDX_BITMASK = 0, 1, 2


def _maps(shape: Sequence[int]) -> int:
    return math.prod(shape[:-2]) if len(shape) >= 3 else 1


def _value_size(value: ValueCodec, maps: int, n: int) -> int:
    """Bytes of a value-codec body holding `maps` groups of `n` values."""
    count = maps * n
    if value is ValueCodec.FLOAT32:
        return 4 * count
    if value is ValueCodec.FLOAT16:
        return 2 * count
    side = 8 * (maps if value in _PER_CHANNEL else 1)
    return side + (count if _LEVELS[value] == 255 else (count + 1) // 2)


def _zstd_bound(n: int) -> int:
    # ZSTD_COMPRESSBOUND(n): the most a zstd frame of n input bytes can take.
    return n + (n >> 8) + ((128 * 1024 - n) >> 11 if n < 128 * 1024 else 0)


def body_size_bounds(spec: CodecSpec, shape: Sequence[int]) -> tuple[int, int]:
    """Smallest and largest body (bytes) a valid encoding of an array of `shape` can have.

    Dense bodies without zstd have one exact size; the wire layer rejects a declared byte
    count outside these bounds before reading anything.
    """
    shape = _check_shape(spec, shape)
    size = math.prod(shape)
    if spec.sparse:
        cells = shape[-2] * shape[-1]
        maps = _maps(shape)
        lo = _SPARSE_HEAD.size + _value_size(spec.value, maps, 0)
        hi = _SPARSE_HEAD.size + max(4 * cells, (cells + 7) // 8) + _value_size(spec.value, maps, cells)
    else:
        lo = hi = _value_size(spec.value, _maps(shape), size // _maps(shape))
    if spec.zstd:
        return 0, _zstd_bound(hi)
    return lo, hi


def _check_shape(spec: CodecSpec, shape: Sequence[int]) -> tuple[int, ...]:
    shape = tuple(int(d) for d in shape)
    if not shape or any(d < 1 for d in shape):
        raise CodecError(f"shape {shape} must have at least one dimension, all positive")
    if spec.sparse and len(shape) < 2:
        raise CodecError(f"sparse cells need an array of at least 2 dimensions, got shape {shape}")
    return shape


# --- value codecs ----------------------------------------------------------------------------

def _scales(groups: np.ndarray, levels: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-group float32 (min, scale = range / levels).

    Rounding the scale to float32 moves the top level by at most levels * 2^-24 of a scale,
    far inside the scale/2 bound, so the maximum needs no special care.
    """
    if groups.shape[1] == 0:
        zeros = np.zeros(groups.shape[0], np.float32)
        return zeros, zeros.copy()
    lo = groups.min(axis=1)
    hi = groups.max(axis=1)
    return lo, ((hi.astype(np.float64) - lo) / levels).astype(np.float32)


def _to_float16(x: np.ndarray) -> np.ndarray:
    """float32 to little-endian float16, rounded to nearest even (IEEE), as numpy's astype does.

    numpy takes a slow path for every value that becomes a float16 subnormal, and probabilities
    near 0 (most of a confidence map) do: 30 candidate maps took 113 ms where torch's conversion,
    which gives the same bits, takes 1 ms. torch is imported here, not at the top, because the
    world process uses this module without loading torch.
    """
    import torch

    x = np.ascontiguousarray(x, dtype=np.float32)
    if not x.flags.writeable:   # torch.from_numpy warns on read-only arrays
        x = x.copy()
    return torch.from_numpy(x).to(torch.float16).numpy().astype("<f2", copy=False)


def _from_float16(half: np.ndarray) -> np.ndarray:
    """float16 to float32 (exact); torch's conversion, 3x faster than numpy's on subnormals."""
    import torch

    half = np.ascontiguousarray(half, dtype="=f2")
    if not half.flags.writeable:
        half = half.copy()
    return torch.from_numpy(half).float().numpy()


def _encode_values(x2d: np.ndarray, value: ValueCodec) -> bytes:
    """Encode a float32 (maps, n) array with a value codec."""
    if value is ValueCodec.FLOAT32:
        return x2d.astype("<f4", copy=False).tobytes()
    if value is ValueCodec.FLOAT16:
        half = _to_float16(x2d)   # overflow becomes inf, reported below as an error
        if not np.isfinite(half).all():
            raise CodecError(f"float16 cannot hold values beyond +-{_FLOAT16_MAX:g}")
        return half.tobytes()
    levels = _LEVELS[value]
    groups = x2d if value in _PER_CHANNEL else x2d.reshape(1, -1)
    lo, scale = _scales(groups, levels)
    # In float64, in place (a sparse search quantises many cell sets). A map whose scale is 0
    # has all its values within 15 * 2^-149 of its min, so x - min rounds to level 0 over 1 too.
    scaled = np.subtract(groups, lo[:, None], dtype=np.float64)
    scaled /= np.where(scale > 0, scale, np.float32(1))[:, None]
    np.rint(scaled, out=scaled)
    np.clip(scaled, 0, levels, out=scaled)
    q = scaled.astype(np.uint8).reshape(-1)
    side = np.stack([lo, scale], axis=1).astype("<f4").tobytes()
    if levels == 15:
        if q.size % 2:
            q = np.append(q, np.uint8(0))
        q = q[0::2] | (q[1::2] << 4)  # first value of each pair in the low nibble
    return side + q.tobytes()


def _decode_values(buf: memoryview, value: ValueCodec, maps: int, n: int) -> np.ndarray:
    """Decode a value-codec body into a float32 (maps, n) array, checking its exact size."""
    expected = _value_size(value, maps, n)
    if len(buf) != expected:
        raise CodecError(f"{value.name.lower()} values: {len(buf)} bytes, expected {expected}")
    if value is ValueCodec.FLOAT32:
        return np.frombuffer(buf, "<f4").astype(np.float32).reshape(maps, n)
    if value is ValueCodec.FLOAT16:
        return _from_float16(np.frombuffer(buf, "<f2")).reshape(maps, n)
    levels = _LEVELS[value]
    groups = maps if value in _PER_CHANNEL else 1
    side = np.frombuffer(buf, "<f4", count=2 * groups).reshape(groups, 2).astype(np.float64)
    if not np.isfinite(side).all() or (side[:, 1] < 0).any():
        raise CodecError("quantisation scales must be finite and non-negative")
    packed = np.frombuffer(buf, np.uint8, offset=8 * groups)
    if levels == 15:
        q = np.empty(2 * packed.size, np.uint8)
        q[0::2] = packed & 0x0F
        q[1::2] = packed >> 4
        if q.size > maps * n and q[-1] != 0:
            raise CodecError("4-bit padding nibble is not zero")
        q = q[:maps * n]
    else:
        q = packed
    q = q.reshape(groups, -1).astype(np.float64)
    return (side[:, :1] + q * side[:, 1:]).astype(np.float32).reshape(maps, n)


def error_bound(array: np.ndarray, value: ValueCodec) -> float:
    """Largest absolute error `value` can make on any element of `array` (see the module doc)."""
    x = _as_float32(array)
    if x.size == 0 or value is ValueCodec.FLOAT32:
        return 0.0
    amax = float(np.abs(x).max())
    if value is ValueCodec.FLOAT16:
        return max(amax * 2.0**-11, 2.0**-25)
    groups = x.reshape(_maps(x.shape), -1) if value in _PER_CHANNEL else x.reshape(1, -1)
    _, scale = _scales(groups, _LEVELS[value])
    return float(scale.max()) / 2 + amax * 2.0**-23


# --- sparse cells ----------------------------------------------------------------------------

def _encode_sparse(x: np.ndarray, value: ValueCodec, threshold: float, score: np.ndarray | None,
                   fill: float) -> bytes:
    h, w = x.shape[-2:]
    cells = h * w
    flat = x.reshape(_maps(x.shape), cells)
    if score is None:
        score = flat.max(axis=0)
    else:
        score = np.asarray(score, dtype=np.float32)
        if score.shape != (h, w):
            raise CodecError(f"score map has shape {score.shape}, expected {(h, w)}")
        if not np.isfinite(score).all():
            raise CodecError("score map must be finite")
    idx = np.flatnonzero(score.reshape(-1) > threshold)
    k = idx.size
    # Pick the smallest index section: a 16-bit list, a 32-bit list or one bit per cell.
    sizes = {_IDX_U32: 4 * k, _IDX_BITMASK: (cells + 7) // 8}
    if cells <= 1 << 16:
        sizes[_IDX_U16] = 2 * k
    fmt = min(sizes, key=lambda f: (sizes[f], f))
    if fmt == _IDX_BITMASK:
        mask = np.zeros(cells, np.uint8)
        mask[idx] = 1
        index = np.packbits(mask, bitorder="little").tobytes()
    else:
        index = idx.astype("<u2" if fmt == _IDX_U16 else "<u4").tobytes()
    head = _SPARSE_HEAD.pack(k, fmt, fill)
    return head + index + _encode_values(np.take(flat, idx, axis=1), value)   # take: 3x faster than flat[:, idx]


def _decode_sparse(buf: memoryview, value: ValueCodec, shape: tuple[int, ...]) -> np.ndarray:
    cells = shape[-2] * shape[-1]
    maps = _maps(shape)
    if len(buf) < _SPARSE_HEAD.size:
        raise CodecError(f"sparse body of {len(buf)} bytes is shorter than its {_SPARSE_HEAD.size}-byte head")
    if bytes(buf[5:8]) != b"\0\0\0":
        raise CodecError("sparse head: reserved bytes are not zero")
    k, fmt, fill = _SPARSE_HEAD.unpack_from(buf)
    if k > cells:
        raise CodecError(f"sparse head: {k} cells declared, the map has {cells}")
    if not math.isfinite(fill):
        raise CodecError("sparse head: fill value is not finite")
    pos = _SPARSE_HEAD.size
    if fmt == _IDX_BITMASK:
        nbytes = (cells + 7) // 8
        if len(buf) < pos + nbytes:
            raise CodecError("sparse cell mask is truncated")
        bits = np.unpackbits(np.frombuffer(buf, np.uint8, count=nbytes, offset=pos), bitorder="little")
        if bits[cells:].any():
            raise CodecError("sparse cell mask: padding bits are not zero")
        idx = np.flatnonzero(bits[:cells])
        if idx.size != k:
            raise CodecError(f"sparse cell mask marks {idx.size} cells, head says {k}")
    elif fmt in (_IDX_U16, _IDX_U32):
        dtype = np.dtype("<u2" if fmt == _IDX_U16 else "<u4")
        nbytes = k * dtype.itemsize
        if len(buf) < pos + nbytes:
            raise CodecError("sparse cell indices are truncated")
        idx = np.frombuffer(buf, dtype, count=k, offset=pos).astype(np.int64)
        if k and (idx[-1] >= cells or (np.diff(idx) <= 0).any()):
            raise CodecError("sparse cell indices must be strictly increasing and inside the map")
    else:
        raise CodecError(f"sparse head: unknown index format {fmt}")
    values = _decode_values(buf[pos + nbytes:], value, maps, k)
    out = np.full((maps, cells), fill, np.float32)
    out[:, idx] = values
    return out


# --- public encode / decode ------------------------------------------------------------------

def _as_float32(array: np.ndarray) -> np.ndarray:
    x = np.asarray(array)
    if not np.issubdtype(x.dtype, np.floating):
        raise CodecError(f"codecs take floating-point arrays, got {x.dtype}")
    x = np.ascontiguousarray(x, dtype=np.float32)
    if not np.isfinite(x).all():
        raise CodecError("array has non-finite values (or values beyond float32)")
    return x


def _compress(inner: bytes, max_bytes: int | None) -> bytes | None:
    """inner as one zstd frame (its size in the frame header), or None once it outgrows max_bytes.

    Always streamed in the same chunks, so a body's bytes do not depend on the limit: a hopeless
    large array costs about as much as the budget, not a whole compression.
    """
    data = memoryview(inner)
    comp = zstandard.ZstdCompressor(level=ZSTD_LEVEL).compressobj(size=len(data))
    out = []
    size = 0
    chunk = 1 << 18
    for start in range(0, len(data), chunk):
        piece = comp.compress(data[start:start + chunk])
        size += len(piece)
        if max_bytes is not None and size > max_bytes:
            return None
        out.append(piece)
    out.append(comp.flush())
    size += len(out[-1])
    return b"".join(out) if max_bytes is None or size <= max_bytes else None


def encode_within(array: np.ndarray, spec: CodecSpec, max_bytes: int | None, *, threshold: float = 0.5,
                  score: np.ndarray | None = None, fill: float = 0.0) -> bytes | None:
    """Encode like `encode`, but return None (cheaply) when the body would exceed `max_bytes`."""
    x = _as_float32(array)
    _check_shape(spec, x.shape)
    if not math.isfinite(fill) or abs(fill) > np.finfo(np.float32).max:
        raise CodecError(f"fill value {fill} must be a finite float32")
    if max_bytes is not None and not spec.zstd and not spec.sparse:
        # Dense sizes are known exactly: skip the work when it cannot fit.
        if body_size_bounds(spec, x.shape)[0] > max_bytes:
            return None
    if spec.sparse:
        inner = _encode_sparse(x, spec.value, threshold, score, fill)
    else:
        inner = _encode_values(x.reshape(_maps(x.shape), -1), spec.value)
    if spec.zstd:
        return _compress(inner, max_bytes)
    return inner if max_bytes is None or len(inner) <= max_bytes else None


def encode(array: np.ndarray, spec: CodecSpec, *, threshold: float = 0.5, score: np.ndarray | None = None,
           fill: float = 0.0) -> bytes:
    """Encode a finite float array (stored as float32) into a body for `spec`.

    Sparse only: cells (the last two axes) whose `score` exceeds `threshold` are sent; `score`
    is an (H, W) map and defaults to the array's max over all other axes (right for confidence
    maps; for features pass a confidence map of the same grid). Unsent cells decode to `fill`.
    """
    body = encode_within(array, spec, None, threshold=threshold, score=score, fill=fill)
    assert body is not None  # no limit given
    return body


def _decompress(buf: memoryview, inner_max: int) -> bytes:
    """The one zstd frame `buf` holds; its declared size is checked against inner_max before
    anything is allocated, and a truncated frame or bytes after it are refused."""
    try:
        declared = zstandard.frame_content_size(buf)
    except zstandard.ZstdError as exc:
        raise CodecError(f"zstd frame header is corrupt: {exc}") from None
    if declared < 0:
        raise CodecError("zstd frame does not declare its size")
    if declared > inner_max:
        raise CodecError(f"zstd frame declares {declared} bytes, more than the {inner_max} of the largest valid body")
    try:
        return zstandard.ZstdDecompressor().decompress(buf, allow_extra_data=False)
    except zstandard.ZstdError as exc:
        raise CodecError(f"zstd frame is corrupt, truncated or followed by extra bytes: {exc}") from None


def decode(body: bytes | memoryview, spec: CodecSpec, shape: Sequence[int],
           dtype: np.dtype | type = np.float32) -> np.ndarray:
    """Decode a body produced by `encode` into an array of `shape` and `dtype`.

    Every length, index and scale is checked and a malformed body raises CodecError. Memory
    use is bounded by prod(shape) elements, which a caller decoding untrusted data must cap
    first (`coperc.comm.wire.decode_message` does).
    """
    shape = _check_shape(spec, shape)
    buf = memoryview(body).cast("B")
    if spec.zstd:
        buf = memoryview(_decompress(buf, body_size_bounds(CodecSpec(spec.value, spec.sparse), shape)[1]))
    if spec.sparse:
        out = _decode_sparse(buf, spec.value, shape)
    else:
        maps = _maps(shape)
        out = _decode_values(buf, spec.value, maps, math.prod(shape) // maps)
    return out.reshape(shape).astype(dtype, copy=False)
