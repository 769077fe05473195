"""A one-line progress bar on stderr, drawn only on a terminal and at most a few times a second."""

from __future__ import annotations

import sys
import time
from typing import Final

__all__ = ["ProgressBar"]

PERIOD_S: Final = 0.25
WIDTH: Final = 30


class ProgressBar:
    def __init__(self, label: str, total: float, enabled: bool = True) -> None:
        self.label, self.total = label, total
        self.enabled = enabled and sys.stderr.isatty()
        self._last = 0.0

    def show(self, done: float, text: str = "", final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not final and now - self._last < PERIOD_S:
            return
        self._last = now
        share = min(done / self.total, 1.0) if self.total > 0 else 1.0
        bar = "#" * round(WIDTH * share)
        print(f"\r{self.label} [{bar:<{WIDTH}}] {text}", end="\n" if final else "", file=sys.stderr, flush=True)
