"""Codecs (round trips within their stated bounds, malformed bodies) and the link budget."""

import math
import struct

import numpy as np
import pytest

from coperc.comm.budget import DEFAULT_LADDER, EncodingMemo, bytes_per_frame, choose_representation
from coperc.comm.codecs import (CodecError, CodecSpec, ValueCodec, body_size_bounds, decode, encode,
                                encode_within, error_bound)
from coperc.comm.wire import HEADER_SIZE, PayloadKind

V = ValueCodec
ALL_SPECS = [CodecSpec(v, s, d) for v in V for s in (False, True) for d in (False, True)]


def confidence(rng, shape=(3, 32, 48)):
    """A confidence-like map: mostly near 0 with blobs near 1, plus exact zeros."""
    field = rng.normal(size=shape).cumsum(axis=-1).cumsum(axis=-2) / 6
    conf = 1 / (1 + np.exp(-(field - 1.5)))
    conf[..., :3, :] = 0.0
    return conf.astype(np.float32)


def features(rng, shape=(16, 12, 10)):
    """Features of any range: every map has its own spread."""
    spread = rng.uniform(0.1, 20, size=shape[:-2] + (1, 1))
    return (rng.normal(size=shape) * spread).astype(np.float32)


def check_within_bound(x, y, value):
    """Every element of y is within the stated bound of x, per map for per-channel codecs."""
    maps = x.reshape(-1, *x.shape[-2:]) if value in (V.UINT8_CH, V.UINT4_CH) else x[None]
    decoded = y.reshape(maps.shape)
    for xm, ym in zip(maps, decoded):
        assert np.abs(ym.astype(np.float64) - xm).max() <= error_bound(xm, value)


@pytest.mark.parametrize("spec", [s for s in ALL_SPECS if not s.sparse], ids=str)
def test_dense_round_trip_within_bound(spec):
    rng = np.random.default_rng(1)
    constant = np.full((3, 4, 5), 0.25, np.float32)
    for x in (confidence(rng), features(rng), features(rng, (2, 3, 5, 7)), constant):
        body = encode(x, spec)
        lo, hi = body_size_bounds(spec, x.shape)
        assert lo <= len(body) <= hi
        if not spec.zstd:
            assert len(body) == lo == hi
        y = decode(body, spec, x.shape)
        assert y.shape == x.shape and y.dtype == np.float32
        check_within_bound(x, y, spec.value)


def test_stated_bounds_are_tight_enough():
    # The documented formulas: uint8 <= range/510, uint4 <= range/30 (+ float32 rounding).
    x = np.linspace(0, 1, 1000, dtype=np.float32).reshape(1, 10, 100)
    assert error_bound(x, V.FLOAT32) == 0
    assert error_bound(x, V.FLOAT16) == pytest.approx(2.0**-11)
    assert error_bound(x, V.UINT8) == pytest.approx(1 / 510, rel=1e-4)
    assert error_bound(x, V.UINT4) == pytest.approx(1 / 30, rel=1e-4)
    for value in (V.UINT8, V.UINT4):
        err = np.abs(decode(encode(x, CodecSpec(value)), CodecSpec(value), x.shape) - x).max()
        assert 0.9 * error_bound(x, value) <= err <= error_bound(x, value)


def test_four_bit_odd_count_and_exact_levels():
    x = np.array([0, 1, 2, 15, 7, 3, 9], np.float32).reshape(1, 1, 7)
    for value in (V.UINT4, V.UINT4_CH):
        body = encode(x, CodecSpec(value))
        assert len(body) == 8 + 4
        np.testing.assert_allclose(decode(body, CodecSpec(value), x.shape), x, atol=1e-6)


def test_float16_refuses_overflow_and_all_refuse_non_finite():
    with pytest.raises(CodecError, match="float16"):
        encode(np.array([[[7e4]]], np.float32), CodecSpec(V.FLOAT16))
    for spec in ALL_SPECS:
        with pytest.raises(CodecError, match="non-finite"):
            encode(np.array([[[0.0, np.nan]]], np.float32), spec)
    with pytest.raises(CodecError, match="floating"):
        encode(np.zeros((1, 2, 2), np.int32), CodecSpec(V.FLOAT32))


@pytest.mark.parametrize("spec", [s for s in ALL_SPECS if s.sparse], ids=str)
def test_sparse_round_trip(spec):
    rng = np.random.default_rng(2)
    x = confidence(rng)
    for threshold in (-math.inf, 0.2, 0.5, 0.9, 2.0):
        body = encode(x, spec, threshold=threshold, fill=0.0)
        y = decode(body, spec, x.shape)
        sent = x.max(axis=0) > threshold
        assert (y[:, ~sent] == 0).all()
        if sent.any():  # the sent cells as 3 maps of 1 x k, as the codec groups them
            check_within_bound(x[:, sent][:, None], y[:, sent][:, None], spec.value)
        assert len(body) <= body_size_bounds(spec, x.shape)[1]


def test_sparse_score_fill_and_index_formats():
    rng = np.random.default_rng(3)
    x = features(rng, (8, 20, 30))
    score = rng.random((20, 30)).astype(np.float32)
    spec = CodecSpec(V.FLOAT32, sparse=True)
    for threshold in (0.99, 0.5, 0.0):  # few cells: 16-bit list; many: bit mask
        y = decode(encode(x, spec, threshold=threshold, score=score, fill=-3.0), spec, x.shape)
        sent = score > threshold
        np.testing.assert_array_equal(y[:, sent], x[:, sent])
        assert (y[:, ~sent] == -3.0).all()
    # More than 2^16 cells and few sent: 32-bit indices.
    big = np.zeros((1, 300, 300), np.float32)
    big[0, [0, 150, 299], [5, 150, 298]] = 1.0
    body = encode(big, spec, threshold=0.5)
    assert len(body) == 12 + 3 * 4 + 3 * 4
    np.testing.assert_array_equal(decode(body, spec, big.shape), big)
    with pytest.raises(CodecError, match="score map"):
        encode(x, spec, score=np.zeros((3, 3)))


def test_zstd_is_lossless_on_top():
    rng = np.random.default_rng(4)
    x = confidence(rng)
    for spec in ALL_SPECS:
        if spec.zstd:
            plain = CodecSpec(spec.value, spec.sparse)
            np.testing.assert_array_equal(decode(encode(x, spec), spec, x.shape),
                                          decode(encode(x, plain), plain, x.shape))


def test_malformed_bodies_raise_codec_error_only():
    rng = np.random.default_rng(5)
    x = confidence(rng, (3, 9, 11))
    for spec in ALL_SPECS:
        body = encode(x, spec, threshold=0.3)
        for cut in range(len(body)):
            with pytest.raises(CodecError):
                decode(body[:cut], spec, x.shape)
        with pytest.raises(CodecError):
            decode(body + b"\0", spec, x.shape)
        for _ in range(30):  # random corruption: either a clean error or some array of the shape
            bad = bytearray(body)
            bad[rng.integers(len(bad))] ^= 1 << rng.integers(8)
            try:
                assert decode(bytes(bad), spec, x.shape).shape == x.shape
            except CodecError:
                pass


def test_sparse_bad_indices_rejected():
    spec = CodecSpec(V.FLOAT32, sparse=True)
    head = struct.pack("<IB3xf", 2, 0, 0.0)
    values = np.zeros(2, "<f4").tobytes()
    for idx in ([3, 1], [1, 1], [0, 20]):  # unsorted, repeated, outside a 4 x 5 map
        with pytest.raises(CodecError, match="indices"):
            decode(head + np.array(idx, "<u2").tobytes() + values, spec, (1, 4, 5))
    with pytest.raises(CodecError, match="index format"):
        decode(struct.pack("<IB3xf", 2, 7, 0.0) + values, spec, (1, 4, 5))
    with pytest.raises(CodecError, match="cells declared"):
        decode(struct.pack("<IB3xf", 21, 0, 0.0), spec, (1, 4, 5))


def test_encode_within_matches_encode():
    rng = np.random.default_rng(6)
    x = confidence(rng)
    for spec in ALL_SPECS:
        size = len(encode(x, spec))
        assert encode_within(x, spec, size) == encode(x, spec)
        assert encode_within(x, spec, size - 1) is None


# --- budget ----------------------------------------------------------------------------------

def test_bytes_per_frame():
    assert bytes_per_frame(27.0, 10) == 337_500
    assert bytes_per_frame(None, 10) is None
    with pytest.raises(ValueError):
        bytes_per_frame(0.0, 10)


def test_sparse_never_exceeds_budget():
    rng = np.random.default_rng(7)
    x = confidence(rng, (3, 40, 40))
    for spec in [s for s in ALL_SPECS if s.sparse]:
        for budget in rng.integers(HEADER_SIZE, 12_000, size=12):
            d = choose_representation(x, PayloadKind.CONFIDENCE, int(budget), [spec])
            if d.sent:
                assert d.wire_bytes == HEADER_SIZE + len(d.body) <= budget
                y = decode(d.body, d.codec, d.shape)
                sent = x.max(axis=0) > d.threshold
                assert sent.sum() == d.cells
                assert (y[:, ~sent] == 0).all()
            else:  # nothing fits only when even the single best cell does not
                one = encode(x, spec, threshold=float(np.unique(x.max(axis=0))[-2]))
                assert HEADER_SIZE + len(one) > budget


def _rank(d, ladder):
    """Lower is more faithful: dense (more candidates, then ladder position), sparse, nothing."""
    if not d.sent:
        return (2,)
    if not d.codec.sparse:
        return (0, -d.shape[0], ladder.index(d.codec))
    return (1, -d.cells)


PAYLOADS = [(PayloadKind.CONFIDENCE, (3, 32, 32)), (PayloadKind.FEATURES, (16, 16, 16)),
            (PayloadKind.CANDIDATES, (6, 3, 16, 16))]


def _payload(kind: PayloadKind, shape: tuple[int, ...], seed: int) -> tuple[np.ndarray, np.ndarray | None]:
    """A payload of `kind` and, for features, the confidence map sparse codecs select cells by."""
    rng = np.random.default_rng(seed)
    x = confidence(rng, shape) if kind != PayloadKind.FEATURES else features(rng, shape)
    return x, (confidence(rng, shape[-2:]) if kind == PayloadKind.FEATURES else None)


@pytest.mark.parametrize("kind,shape", PAYLOADS)
def test_budget_selection_is_monotone(kind, shape):
    x, score = _payload(kind, shape, seed=8)
    ladder = list(DEFAULT_LADDER)
    ranks = []
    for budget in np.unique(np.geomspace(50, 4 * x.nbytes, 60).astype(int)):
        d = choose_representation(x, kind, int(budget), score=score)
        assert d.wire_bytes <= budget
        ranks.append(_rank(d, ladder))
    assert ranks == sorted(ranks, reverse=True)
    assert ranks[0] == (2,) and ranks[-1] == (0, -x.shape[0], 0)
    assert len(set(ranks)) > 8  # the sweep really crossed dense, sparse and nothing
    unlimited = choose_representation(x, kind, None)
    assert unlimited.codec == CodecSpec(V.FLOAT32) and unlimited.shape == x.shape


@pytest.mark.parametrize("kind,shape", PAYLOADS)
def test_a_shared_memo_gives_the_decisions_of_separate_calls(kind, shape):
    x, score = _payload(kind, shape, seed=10)
    budgets = [int(b) for b in np.geomspace(50, 4 * x.nbytes, 25)]
    memo = EncodingMemo()
    # budgets up, down and up again, unlimited among them: cached bodies answer smaller and larger limits
    for budget in [*budgets[::3], None, *budgets[::-2], *budgets]:
        alone = choose_representation(x, kind, budget, score=score)
        shared = choose_representation(x, kind, budget, score=score, memo=memo)
        assert (shared.codec, shared.shape, shared.body, shared.threshold, shared.cells, shared.wire_bytes) == \
            (alone.codec, alone.shape, alone.body, alone.threshold, alone.cells, alone.wire_bytes), budget
    with pytest.raises(ValueError, match="one memo serves one array"):
        choose_representation(x.copy(), kind, None, memo=memo)


def test_budget_reduces_candidates_before_going_sparse():
    rng = np.random.default_rng(9)
    x = rng.random((10, 3, 16, 16)).astype(np.float32)  # incompressible: sizes are exact
    per_candidate = 3 * 8 + 3 * 16 * 16 // 2  # 4-bit: (min, scale) and 128 bytes per map
    budget = HEADER_SIZE + 4 * per_candidate + 10
    d = choose_representation(x, PayloadKind.CANDIDATES, budget)
    assert d.shape[0] == 4 and d.codec == CodecSpec(V.UINT4_CH) and d.wire_bytes <= budget
    budget = HEADER_SIZE + per_candidate // 2
    d = choose_representation(x, PayloadKind.CANDIDATES, budget)
    assert d.codec.sparse and d.shape == (1, 3, 16, 16) and d.wire_bytes <= budget
    nothing = choose_representation(x, PayloadKind.CANDIDATES, HEADER_SIZE - 1)
    assert not nothing.sent and "header" in nothing.reason


def _reference_sparse(x, kind, budget, score, ladder):
    """The sparse choice written plainly: every codec in ladder order, each with its full binary
    search over the number of distinct scores sent; the most cells wins, ties to the earlier codec."""
    body_budget = budget - HEADER_SIZE
    levels = np.unique(score)[::-1]
    best = None
    for spec in ladder:
        def fits(j):
            t = float(levels[j]) if j < levels.size else -math.inf
            body = encode(x, spec, threshold=t, score=score)
            return (t, body) if len(body) <= body_budget else None
        found = fits(1)
        if found is None:
            continue
        lo, hi = 1, levels.size
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if (hit := fits(mid)) is None:
                hi = mid - 1
            else:
                lo, found = mid, hit
        cells = int((score > found[0]).sum())
        if best is None or cells > best[2]:
            best = spec, found[0], cells, found[1]
    return best


@pytest.mark.parametrize("seed", range(4))
def test_sparse_choice_equals_every_codec_searched_in_full(seed):
    """The budget stops a finer codec's search once it cannot beat a coarser one's: same choice."""
    rng = np.random.default_rng(seed)
    x = features(rng, (12, 16, 16))
    if seed % 2:   # few distinct values: runs that compress well, sizes far from monotone
        x = np.round(x / 8) * 8
    score = np.abs(x).max(axis=0)
    ladder = [s for s in DEFAULT_LADDER if s.sparse]
    seen = set()
    for budget in np.unique(np.geomspace(HEADER_SIZE + 20, 3000, 30).astype(int)):
        d = choose_representation(x, PayloadKind.FEATURES, int(budget), ladder, score=score)
        ref = _reference_sparse(x, PayloadKind.FEATURES, int(budget), score, ladder)
        if ref is None:
            assert not d.sent
            continue
        assert (d.codec, d.threshold, d.cells, d.body) == ref, budget
        seen.add(d.codec)
    assert len(seen) >= 2   # the budgets reached more than one winner


def test_float16_is_ieee_round_to_nearest_even():
    """float16 bodies hold the IEEE half of each value (subnormals, signed zeros, the top of the
    range), as numpy's reference conversion gives it, and decode to its exact float32 value."""
    rng = np.random.default_rng(3)
    special = np.array([0.0, -0.0, 1.0, -2.5, 65504.0, 65519.99, -65519.99, 2.0**-24, 2.0**-25,
                        2.0**-25 * 1.0001, 3 * 2.0**-26, 6.1e-5, 6.0e-5, 1e-8, -1e-6], np.float32)
    values = np.concatenate([special, rng.normal(size=5000).astype(np.float32),
                             (10.0 ** rng.uniform(-9, 4.8, 20000) * rng.choice([-1, 1], 20000)).astype(np.float32)])
    body = encode(values, CodecSpec(V.FLOAT16))
    reference = values.astype("<f2")
    assert body == reference.tobytes()
    decoded = decode(body, CodecSpec(V.FLOAT16), values.shape)
    assert decoded.dtype == np.float32
    assert np.array_equal(decoded, reference.astype(np.float32))
    assert np.array_equal(np.signbit(decoded), np.signbit(reference))
    with pytest.raises(CodecError, match="65504"):
        encode(np.array([65520.0], np.float32), CodecSpec(V.FLOAT16))
