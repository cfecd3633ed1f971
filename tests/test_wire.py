"""Wire format: round trips, and every field of a hostile message validated before use."""

import re
import struct
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
import zstandard

from coperc.comm.codecs import CodecSpec, ValueCodec, encode
from coperc.comm.wire import (ERROR_CODES, HEADER, HEADER_SIZE, MAGIC, MAX_ELEMENTS, VERSION, DType,
                              PayloadKind, WireError, decode_message, encode_message)

RUN = "run-7f3a"
CAP = 1 << 20
V = ValueCodec
ALL_SPECS = [CodecSpec(v, s, d) for v in V for s in (False, True) for d in (False, True)]


def conf_map(shape=(3, 8, 6), seed=0):
    rng = np.random.default_rng(seed)
    x = rng.random(shape).astype(np.float32)
    x[x < 0.4] = 0.0
    return x


def message(x=None, spec=CodecSpec(V.UINT8_CH), kind=PayloadKind.CONFIDENCE, **fields):
    x = conf_map() if x is None else x
    args = dict(run=RUN, sender=3, frame=42, capture_time=4.2, pose=(10.5, -3.25, 0.7), kind=kind,
                codec=spec, shape=x.shape, body=encode(x, spec))
    args.update(fields)
    return encode_message(**args)


def decode(data, **kw):
    return decode_message(data, expected_run=kw.pop("run", RUN), max_body_bytes=kw.pop("cap", CAP), **kw)


def code_of(data, **kw):
    with pytest.raises(WireError) as info:
        decode(data, **kw)
    assert info.value.code in ERROR_CODES
    return info.value.code


def raw_header(**over):
    """A header with chosen field values and a correct header CRC (to reach later checks)."""
    f = dict(magic=MAGIC, version=VERSION, kind=2, dtype=1, value=1, flags=0, ndim=3, reserved=0,
             run=RUN.encode().ljust(16, b"\0"), sender=1, frame=2, nbytes=4 * 3 * 2 * 2, t=0.0, x=0.0,
             y=0.0, yaw=0.0, shape=(3, 2, 2, 0), body_crc=0)
    f.update(over)
    head = HEADER.pack(f["magic"], f["version"], f["kind"], f["dtype"], f["value"], f["flags"], f["ndim"],
                       f["reserved"], f["run"], f["sender"], f["frame"], f["nbytes"], f["t"], f["x"], f["y"],
                       f["yaw"], *f["shape"], f["body_crc"], 0)
    return head[:92] + struct.pack("<I", zlib.crc32(head[:92]))


def with_body(body, **over):
    return raw_header(nbytes=len(body), body_crc=zlib.crc32(body), **over) + body


def test_header_layout():
    assert HEADER_SIZE == 96
    data = message()
    assert data[:4] == b"CPRC" and struct.unpack_from("<H", data, 4)[0] == 2
    assert struct.unpack_from("<I", data, 36)[0] == len(data) - 96
    assert struct.unpack_from("<d", data, 40)[0] == 4.2


@pytest.mark.parametrize("spec", ALL_SPECS, ids=str)
def test_round_trip(spec):
    x = conf_map((3, 16, 12))
    msg = decode(message(x, spec))
    assert (msg.run, msg.sender, msg.frame, msg.capture_time) == (RUN, 3, 42, 4.2)
    assert msg.pose == (10.5, -3.25, 0.7) and msg.kind is PayloadKind.CONFIDENCE
    assert msg.codec == spec and msg.shape == x.shape and msg.array.dtype == np.float32
    sent = x.max(axis=0) > 0.5 if spec.sparse else np.ones(x.shape[1:], bool)
    assert np.abs(msg.array - x)[:, sent].max() <= 1 / 30 + 1e-6


def test_kinds_and_dtypes():
    rng = np.random.default_rng(1)
    feats = (rng.normal(size=(5, 4, 4)) * 30).astype(np.float32)
    msg = decode(message(feats, CodecSpec(V.FLOAT32), PayloadKind.FEATURES, dtype=DType.FLOAT16))
    assert msg.array.dtype == np.float16 and msg.kind is PayloadKind.FEATURES
    np.testing.assert_allclose(msg.array, feats, rtol=1e-3, atol=1e-3)
    cands = conf_map((4, 3, 5, 5))
    msg = decode(message(cands, CodecSpec(V.FLOAT16), PayloadKind.CANDIDATES))
    np.testing.assert_allclose(msg.array, cands, atol=1e-3)


def test_sender_side_refusals():
    x = conf_map()
    with pytest.raises(ValueError, match="run id"):
        message(run="r" * 17)
    with pytest.raises(WireError, match="3 x H x W"):
        message(shape=(4, 8, 6))
    with pytest.raises(WireError, match="must be"):
        message(body=encode(x, CodecSpec(V.UINT8_CH))[:-1])
    with pytest.raises(WireError, match="finite"):
        message(capture_time=float("nan"))
    with pytest.raises(WireError, match="32 bits"):
        message(frame=2**32)


def test_truncated_at_every_offset():
    data = message(conf_map((3, 4, 4)), CodecSpec(V.UINT4, sparse=True, zstd=True))
    for cut in range(len(data)):
        code = code_of(data[:cut])
        assert code == "truncated"
    with pytest.raises(WireError, match=r"truncated header: 12 of 96 bytes"):
        decode(data[:12])
    assert code_of(data + b"\0") == "bad_length"


def test_random_bytes_never_escape_as_other_errors():
    rng = np.random.default_rng(2)
    good = message()
    for i in range(2000):
        n = int(rng.integers(0, 300))
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        if i % 2:  # a plausible start, so the fuzz gets past the first checks
            data = good[:int(rng.integers(0, 96))] + data
        code_of(data)
    for i in range(300):  # random header fields under a valid header checksum
        head = bytearray(rng.integers(0, 256, 92, dtype=np.uint8).tobytes())
        head[:6] = good[:6]
        head[12:28] = good[12:28]
        data = bytes(head) + struct.pack("<I", zlib.crc32(head)) + good[96:]
        code_of(data)


def test_every_header_byte_is_protected():
    data = message()
    for i in range(HEADER_SIZE):
        bad = bytearray(data)
        bad[i] ^= 0x10
        code = code_of(bytes(bad))
        expected = "bad_magic" if i < 4 else "bad_version" if i < 6 else "bad_header_checksum"
        assert code == expected, i


def test_magic_version_run():
    data = message()
    assert code_of(b"XPRC" + data[4:]) == "bad_magic"
    assert code_of(raw_header(version=1)) == "bad_version"   # zlib bodies: no longer read
    with pytest.raises(WireError, match="run b'run-7f3a', expected 'other'") as info:
        decode(data, run="other")
    assert info.value.code == "wrong_run"


@pytest.mark.parametrize("over,code", [
    (dict(kind=0), "bad_enum"), (dict(kind=9), "bad_enum"), (dict(dtype=3), "bad_enum"),
    (dict(value=0), "bad_enum"), (dict(value=7), "bad_enum"), (dict(flags=4), "bad_enum"),
    (dict(reserved=1), "bad_field"), (dict(t=float("inf")), "bad_field"),
    (dict(yaw=float("nan")), "bad_field"),
    (dict(ndim=0), "bad_shape"), (dict(ndim=5), "bad_shape"), (dict(shape=(3, 2, 2, 7)), "bad_shape"),
    (dict(shape=(3, 0, 2, 0)), "bad_shape"), (dict(shape=(4, 2, 2, 0)), "bad_shape"),
    (dict(kind=1), "bad_shape"), (dict(nbytes=47), "bad_length"), (dict(nbytes=49), "bad_length"),
])
def test_header_fields_validated(over, code):
    body = np.zeros(12, "<f4").tobytes()
    fields = dict(nbytes=len(body), body_crc=zlib.crc32(body))
    fields.update(over)
    assert code_of(raw_header(**fields) + body) == code


def test_huge_declarations_never_allocate():
    tracemalloc.start()
    try:
        # 2^32-1 x ... elements, and a 4 GiB body: refused from the header alone.
        huge_shape = raw_header(kind=3, shape=(2**32 - 1, 2**32 - 1, 2**32 - 1, 0), nbytes=2**32 - 1)
        assert code_of(huge_shape) == "too_large"
        assert code_of(raw_header(kind=3, shape=(64, 1024, 1024, 0), nbytes=2**32 - 1)) == "too_large"
        assert code_of(raw_header(kind=3, shape=(2, 2, 2, 0), nbytes=2**32 - 1), cap=1 << 40) == "bad_length"
        # Two zstd bombs: 10 MB of zeros in a few hundred bytes, within the zstd bound of a
        # 3 x 64 x 64 uint8 map (12 kB decompressed), so they get past the length check to the
        # decompressor; one declares its 10 MB, the other no size at all.
        chunk, bombs = bytes(1 << 20), []
        for size in (10 << 20, -1):
            comp = zstandard.ZstdCompressor(level=19).compressobj(size=size)
            bombs.append(b"".join(comp.compress(chunk) for _ in range(10)) + comp.flush())
        del chunk
        tracemalloc.reset_peak()
        for bomb in bombs:
            assert code_of(with_body(bomb, value=3, flags=2, shape=(3, 64, 64, 0))) == "bad_body"
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20   # a tenth of what decompressing either bomb would take
    # The element cap holds for what a small sparse body could otherwise expand into.
    assert MAX_ELEMENTS <= 1 << 25
    body = struct.pack("<IB3xf", 0, 0, 0.0)
    assert code_of(with_body(body, kind=3, value=1, flags=1, shape=(64, 1024, 1024, 0))) == "too_large"
    small_cap = code_of(with_body(body, kind=3, value=1, flags=1, shape=(4, 64, 64, 0)), max_elements=1000)
    assert small_cap == "too_large"


def test_body_checksum_and_structure():
    data = bytearray(message(spec=CodecSpec(V.UINT8_CH, sparse=True)))
    for i in (96, len(data) // 2 + 48, len(data) - 1):
        bad = bytearray(data)
        bad[i] ^= 0x01
        assert code_of(bytes(bad)) == "checksum_mismatch"
    # Correct checksums around a malformed body: sparse indices out of order.
    body = struct.pack("<IB3xf", 2, 0, 0.0) + np.array([3, 1], "<u2").tobytes() + np.zeros(6, "<f4").tobytes()
    assert code_of(with_body(body, flags=1)) == "bad_body"
    assert code_of(with_body(b"\x78\x9c" + bytes(40), value=1, flags=2)) == "bad_body"


def test_values_checked():
    nan = np.full(12, np.nan, "<f4").tobytes()
    assert code_of(with_body(nan)) == "bad_values"
    assert code_of(with_body(nan, kind=3)) == "bad_values"
    big = np.full(12, 5.0, "<f4").tobytes()
    assert code_of(with_body(big)) == "bad_values"  # a confidence of 5
    assert decode(with_body(big, kind=3)).array.max() == 5.0  # features may take any value


def _doc_example():
    text = (Path(__file__).resolve().parents[1] / "docs" / "wire-format.md").read_text()
    code = re.search(r"## Example.*?```python\n(.*?)```", text, re.S).group(1)
    namespace = {}
    exec(compile(code, "wire-format.md", "exec"), namespace)
    return namespace["read_message"]


@pytest.mark.parametrize("spec", ALL_SPECS, ids=str)
def test_documented_plain_python_reader(spec):
    read_message = _doc_example()
    x = conf_map((2, 3, 9, 7))
    data = message(x, spec, PayloadKind.CANDIDATES)
    fields, array = read_message(data)
    assert fields == dict(run=RUN, sender=3, frame=42, capture_time=4.2, pose=(10.5, -3.25, 0.7),
                          kind="candidates")
    np.testing.assert_array_equal(array, decode(data).array)
