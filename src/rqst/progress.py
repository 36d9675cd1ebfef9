"""The one progress line of every long step (a run's labels, a sweep's runs, a
collection's episodes, a fit's steps): count, figures, elapsed time, ETA; and `plural`,
the count of a noun in every message."""

from __future__ import annotations

import sys
import time
from typing import TextIO


def plural(n: int, one: str, many: str | None = None) -> str:
    """`1 query`, `2 queries` (`many`; by default `one` + s)."""
    return f"{n} {one if n == 1 else (many or one + 's')}"


class Bar:
    """`[label] 12/40 episodes | 180 frames/s | loss 0.31 | 20s elapsed, ETA 47s`.

    On a terminal the line is redrawn in place; otherwise a line is printed every
    `every_s` seconds, at the end, and whenever an update is forced (a new evaluation, a
    finished run), so logs stay short. `start` counts work done before (a resumed run's
    labels): shown from the first line on, left out of the ETA. The latest figures stay on
    the line until new ones come.
    """

    def __init__(
        self,
        label: str,
        total: int,
        unit: str,
        *,
        enabled: bool = True,
        start: int = 0,
        every_s: float = 10.0,
        stream: TextIO | None = None,
    ) -> None:
        self.label, self.total, self.unit, self.enabled = label, total, unit, enabled
        self.n = self.first = start
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.every_s = every_s
        self.figures: dict[str, str] = {}
        self.t0 = self.last_print = time.perf_counter()

    def update(self, n: int, figures: dict[str, str] | None = None, *, force: bool = False) -> None:
        """Sets the count to `n` (at least `start`) and redraws with `figures` (name →
        formatted value; None keeps the last); `force` prints even off a terminal."""
        self.n = n = max(n, self.first)
        if figures is not None:
            self.figures = figures
        if not self.enabled:
            return
        now = time.perf_counter()
        if not (self.tty or force) and now - self.last_print < self.every_s and n < self.total:
            return
        self.last_print = now
        elapsed = now - self.t0
        parts = [f"[{self.label}] {n}/{self.total} {self.unit}"]
        parts += [f"{k} {v}" for k, v in self.figures.items()]
        timing = f"{elapsed:.0f}s elapsed"
        done = n - self.first
        if done > 0 and n < self.total:
            timing += f", ETA {elapsed / done * (self.total - n):.0f}s"
        line = " | ".join([*parts, timing])
        if self.tty:
            print("\r" + line.ljust(110), end="", file=self.stream, flush=True)
        else:
            print(line, file=self.stream, flush=True)

    def close(self) -> float:
        """Ends the line; returns the seconds since the bar started."""
        if self.enabled and self.tty:
            print(file=self.stream, flush=True)
        return time.perf_counter() - self.t0
