"""A one-line progress bar on stderr for long jobs (no dependency; quiet when not a terminal)."""

from __future__ import annotations

import sys
import time
from typing import Callable, Iterable, Iterator, TypeVar

T = TypeVar("T")


class ProgressBar:
    """`label [####    ] k/total  rate unit/s  eta`, redrawn by `update(done)`.

    On a terminal the bar redraws in place; otherwise it prints a line every 10 % so logs of
    CI and batch jobs stay short. `status`, when given, is called at each redraw and its text
    appended (a loss, say).
    """

    def __init__(self, total: int, label: str, unit: str = "frames",
                 status: Callable[[], str] | None = None) -> None:
        self.total, self.label, self.unit, self.status = total, label, unit, status
        self.stream = sys.stderr
        self.live = self.stream.isatty()
        self.start = time.perf_counter()
        self.done = 0
        self._last_decile = -1

    def update(self, done: int) -> None:
        """Show `done` of `total` finished."""
        self.done = done
        elapsed = time.perf_counter() - self.start
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else 0.0
        filled = int(30 * done / max(self.total, 1))
        line = (f"{self.label} [{'#' * filled}{' ' * (30 - filled)}] {done}/{self.total}  "
                f"{rate:.1f} {self.unit}/s  eta {eta:.0f}s")
        if self.status is not None:
            line += "  " + self.status()
        decile = int(10 * done / max(self.total, 1))
        if self.live:
            self.stream.write("\r" + line)
            self.stream.flush()
        elif decile != self._last_decile:
            self.stream.write(line + "\n")
            self._last_decile = decile

    def close(self) -> None:
        """End the bar's line."""
        if self.live and self.done:
            self.stream.write("\n")


def progress(items: Iterable[T], total: int, label: str, unit: str = "frames",
             status: Callable[[], str] | None = None) -> Iterator[T]:
    """Yield `items`, drawing a ProgressBar as they go."""
    bar = ProgressBar(total, label, unit, status)
    for done, item in enumerate(items, start=1):
        yield item
        bar.update(done)
    bar.close()
