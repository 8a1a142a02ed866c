"""A minimal progress bar on stderr, so long steps show they are alive."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


class Progress:
    """Counts work done and redraws one stderr line at most ten times a second.

    Silent when ``enabled`` is false, or when stderr is not a terminal and
    ``force`` is not set (then it prints one line at the end only).
    """

    def __init__(self, label: str, total: int | None = None, enabled: bool = True):
        self.label = label
        self.total = total
        self.enabled = enabled
        self.done = 0
        self._start = time.monotonic()
        self._last_draw = 0.0
        self._tty = sys.stderr.isatty()

    def update(self, n: int = 1) -> None:
        self.done += n
        now = time.monotonic()
        if self.enabled and self._tty and now - self._last_draw > 0.1:
            self._last_draw = now
            self._draw(now)

    def _draw(self, now: float, end: str = "\r") -> None:
        elapsed = now - self._start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        if self.total:
            frac = min(self.done / self.total, 1.0)
            bar = "#" * int(frac * 24)
            eta = (self.total - self.done) / rate if rate > 0 else 0.0
            text = (f"{self.label:<28} [{bar:<24}] {self.done}/{self.total}"
                    f"  {rate:7.1f}/s  eta {eta:5.0f}s")
        else:
            text = f"{self.label:<28} {self.done}  {rate:7.1f}/s  {elapsed:5.1f}s"
        sys.stderr.write(text + end)
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            self._draw(time.monotonic(), end="\n")

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def track(items: Iterable[T], label: str, total: int | None = None,
          enabled: bool = True) -> Iterator[T]:
    """Yield from ``items`` while drawing a progress bar."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with Progress(label, total, enabled) as bar:
        for item in items:
            yield item
            bar.update()
