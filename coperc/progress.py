"""A one-line progress bar on stderr for long jobs (no dependency; silent when not a terminal)."""

from __future__ import annotations

import sys
import time
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")


def progress(items: Iterable[T], total: int, label: str, unit: str = "frames") -> Iterator[T]:
    """Yield `items`, redrawing `label [####    ] k/total  rate unit/s  eta` as they go.

    On a terminal the bar redraws in place; otherwise it prints a line every 10 % so logs of
    CI and batch jobs stay short.
    """
    stream = sys.stderr
    live = stream.isatty()
    start = time.perf_counter()
    last_decile = -1
    done = 0
    for done, item in enumerate(items, start=1):
        yield item
        elapsed = time.perf_counter() - start
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (total - done) / rate if rate > 0 else 0.0
        filled = int(30 * done / max(total, 1))
        line = (f"{label} [{'#' * filled}{' ' * (30 - filled)}] {done}/{total}  "
                f"{rate:.1f} {unit}/s  eta {eta:.0f}s")
        decile = int(10 * done / max(total, 1))
        if live:
            stream.write("\r" + line)
            stream.flush()
        elif decile != last_decile:
            stream.write(line + "\n")
            last_decile = decile
    if live and done:
        stream.write("\n")
