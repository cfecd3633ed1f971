"""Link budget: fit one message per frame into what the link carries.

A link of B Mbps at F frames per second carries B * 1e6 / 8 / F bytes per frame, and those are
bytes on the wire: the 96-byte header counts. `choose_representation` picks the most faithful
representation that fits:

1. dense codecs, in the order given (most faithful first); the first that fits wins;
2. for `candidates` only, fewer candidates: the largest n < N for which a dense codec fits
   (the first n are kept, so order candidates by importance beforehand), with the most
   faithful codec that fits at that n; failing that, one candidate goes on to step 3;
3. sparse codecs: for each, the lowest threshold that fits (the most cells); the one sending
   the most cells wins, ties to the earlier one, because a dropped cell loses its whole value
   while coarser quantisation of a kept one loses at most a few percent of its range;
4. otherwise nothing is sent.

Every size is that of the actual encoded body, so the chosen message never exceeds the budget.

One array is often fitted to several budgets (a vehicle sends one message per bandwidth level):
an `EncodingMemo` shared by those calls encodes each representation once, and gives exactly
the bodies and decisions the calls would make on their own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from coperc.comm.codecs import CodecSpec, ValueCodec, body_size_bounds, encode_within
from coperc.comm.wire import HEADER_SIZE, PayloadKind, check_shape

_V = ValueCodec
DEFAULT_LADDER: tuple[CodecSpec, ...] = (
    CodecSpec(_V.FLOAT32), CodecSpec(_V.FLOAT32, zstd=True),
    CodecSpec(_V.FLOAT16), CodecSpec(_V.FLOAT16, zstd=True),
    CodecSpec(_V.UINT8_CH), CodecSpec(_V.UINT8_CH, zstd=True),
    CodecSpec(_V.UINT4_CH), CodecSpec(_V.UINT4_CH, zstd=True),
    CodecSpec(_V.FLOAT16, sparse=True, zstd=True),
    CodecSpec(_V.UINT8_CH, sparse=True, zstd=True),
    CodecSpec(_V.UINT4_CH, sparse=True, zstd=True),
)
"""Most faithful first; per-tensor quantisation is left out since per-map scales cost 8 bytes
a map and never do worse."""


def bytes_per_frame(bandwidth_mbps: float | None, frame_rate: float) -> int | None:
    """Wire bytes one frame may carry on a link (None: unlimited)."""
    if frame_rate <= 0:
        raise ValueError(f"frame rate {frame_rate} must be positive")
    if bandwidth_mbps is None:
        return None
    if bandwidth_mbps <= 0:
        raise ValueError(f"bandwidth {bandwidth_mbps} Mbps must be positive (None for unlimited)")
    return int(bandwidth_mbps * 1e6 / 8 / frame_rate)


@dataclass(frozen=True, eq=False)
class Decision:
    """What to send: `codec` None means nothing fits and nothing is sent.

    `shape` is that of the array sent (fewer candidates than given, possibly), `threshold` the
    sparse threshold (cells whose score exceeds it were sent; None for dense codecs), `cells`
    the number of H x W cells sent and `wire_bytes` the message size, header included.
    """

    codec: CodecSpec | None
    shape: tuple[int, ...]
    body: bytes
    threshold: float | None
    cells: int
    wire_bytes: int
    reason: str

    @property
    def sent(self) -> bool:
        """Whether a message is sent at all."""
        return self.codec is not None


class EncodingMemo:
    """The bodies already encoded for one array (with its score and fill), whatever the budget.

    `encode_within` gives the same bytes for every limit a body fits in (a zstd stream is fed
    in the same chunks and only stopped early when it outgrows the limit), so the memo encodes
    each representation once, in full, and answers every limit by comparing sizes. Use one memo
    per array.
    """

    def __init__(self) -> None:
        self._array: np.ndarray | None = None
        self._bodies: dict[tuple, bytes] = {}

    def bind(self, array: np.ndarray) -> None:
        """Tie the memo to `array` on first use; a memo met with another array is a bug."""
        if self._array is None:
            self._array = array
        elif self._array is not array:
            raise ValueError("EncodingMemo: one memo serves one array (and its score and fill)")

    def within(self, x: np.ndarray, spec: CodecSpec, max_bytes: int | None, **kw: float | np.ndarray) -> bytes | None:
        """`encode_within(x, spec, max_bytes, **kw)`; x is the bound array or a prefix of it (fewer candidates)."""
        if max_bytes is not None and not spec.zstd and not spec.sparse \
                and body_size_bounds(spec, x.shape)[0] > max_bytes:
            return None   # a dense size is known exactly: no need to encode what cannot fit
        key = (spec, x.shape, kw.get("threshold"))
        body = self._bodies.get(key)
        if body is None:
            body = encode_within(x, spec, None, **kw)
            self._bodies[key] = body
        return body if max_bytes is None or len(body) <= max_bytes else None


def _first_dense(x: np.ndarray, ladder: Sequence[CodecSpec], body_budget: int | None, memo: EncodingMemo
                 ) -> tuple[CodecSpec, bytes] | None:
    for spec in ladder:
        body = memo.within(x, spec, body_budget)
        if body is not None:
            return spec, body
    return None


def _best_sparse(x: np.ndarray, ladder: Sequence[CodecSpec], body_budget: int | None,
                 score: np.ndarray, fill: float, memo: EncodingMemo) -> tuple[CodecSpec, float, int, bytes] | None:
    """The sparse codec and threshold sending the most cells within the budget (ties: the earlier codec)."""
    levels = np.unique(score)[::-1]  # distinct scores, highest first
    flat = score.reshape(-1)

    def threshold(j: int) -> float:
        # The j highest distinct scores are sent; -inf sends every cell. More j, strictly more cells.
        return float(levels[j]) if j < levels.size else -math.inf

    if body_budget is None:   # every codec sends every cell: the first wins the tie
        spec = ladder[0]
        return spec, -math.inf, flat.size, memo.within(x, spec, None, threshold=-math.inf, score=score, fill=fill)
    best = None   # (j, spec, body) of the winner so far
    # Coarser codecs fit more cells, so the search goes from the last codec to the first: the
    # later searches need only run until they can no longer reach the winner's j (each codec
    # visited is earlier in the ladder than the winner, so reaching it is enough to win the tie).
    # Which codec wins and with what does not depend on that order.
    for spec in reversed(ladder):
        body = memo.within(x, spec, body_budget, threshold=threshold(1), score=score, fill=fill)
        if body is None:
            continue
        # Binary search on the number of distinct scores sent; only sizes actually
        # measured are accepted, so the result fits even where zstd is not monotone.
        lo, hi, found = 1, levels.size, (1, body)
        while lo < hi and (best is None or hi >= best[0]):
            mid = (lo + hi + 1) // 2
            body = memo.within(x, spec, body_budget, threshold=threshold(mid), score=score, fill=fill)
            if body is None:
                hi = mid - 1
            else:
                lo, found = mid, (mid, body)
        if best is None or found[0] >= best[0]:   # then the search ran to its end
            best = found[0], spec, found[1]
    if best is None:
        return None
    j, spec, body = best
    t = threshold(j)
    return spec, t, int(np.count_nonzero(flat > t)), body


def choose_representation(array: np.ndarray, kind: PayloadKind, budget_bytes: int | None,
                          ladder: Sequence[CodecSpec] = DEFAULT_LADDER, *,
                          score: np.ndarray | None = None, fill: float = 0.0,
                          memo: EncodingMemo | None = None) -> Decision:
    """Pick the most faithful representation of `array` whose message fits `budget_bytes`.

    `ladder` lists codecs most faithful first (dense and sparse may be mixed; see the
    module doc for how they are weighed). `score` is the (H, W) map sparse codecs select cells
    by (default: the max over the other axes of what is sent, of its magnitude for `features`,
    which have no background level); `fill` is what unsent cells
    decode to. `budget_bytes` None means unlimited: the first dense codec is used. `memo`: share
    one between the calls that fit the same array (same score and fill) to several budgets.
    """
    memo = memo if memo is not None else EncodingMemo()
    memo.bind(array)
    x = np.ascontiguousarray(array, dtype=np.float32)
    shape = check_shape(PayloadKind(kind), x.shape)
    body_budget = None if budget_bytes is None else budget_bytes - HEADER_SIZE
    cells = shape[-2] * shape[-1]
    of = "unlimited" if budget_bytes is None else str(budget_bytes)
    if body_budget is not None and body_budget < 0:
        return Decision(None, (), b"", None, 0, 0,
                        f"nothing sent: a budget of {budget_bytes} bytes is below the "
                        f"{HEADER_SIZE}-byte header")
    dense = [c for c in ladder if not c.sparse]
    sparse = [c for c in ladder if c.sparse]

    def dense_decision(arr: np.ndarray, hit: tuple[CodecSpec, bytes], note: str) -> Decision:
        spec, body = hit
        return Decision(spec, arr.shape, body, None, cells, HEADER_SIZE + len(body),
                        f"{spec}{note}: {HEADER_SIZE + len(body)} bytes of {of}")

    hit = _first_dense(x, dense, body_budget, memo)
    if hit is not None:
        return dense_decision(x, hit, "")
    if kind == PayloadKind.CANDIDATES and shape[0] > 1:
        # Fitting is monotone in n (exactly without zstd, nearly with it): binary search for
        # the largest n; every n accepted was measured, so it fits.
        lo, hi, found = 0, shape[0] - 1, None
        while lo < hi:
            mid = (lo + hi + 1) // 2
            hit = _first_dense(x[:mid], dense, body_budget, memo)
            if hit is None:
                hi = mid - 1
            else:
                lo, found = mid, hit
        if found is not None:
            return dense_decision(x[:lo], found, f" on {lo} of {shape[0]} candidates")
        x = x[:1]
    if sparse:
        magnitude = np.abs(x) if kind == PayloadKind.FEATURES else x
        sel = score if score is not None else magnitude.reshape(-1, cells).max(axis=0).reshape(shape[-2:])
        pick = _best_sparse(x, sparse, body_budget, np.asarray(sel, dtype=np.float32), fill, memo)
        if pick is not None:
            spec, t, sent, body = pick
            return Decision(spec, x.shape, body, t, sent, HEADER_SIZE + len(body),
                            f"{spec}: {sent} of {cells} cells with score > {t:.4g}, "
                            f"{HEADER_SIZE + len(body)} bytes of {of}")
    return Decision(None, (), b"", None, 0, 0, f"nothing sent: no representation fits {budget_bytes} bytes")
