"""A one-line text progress bar with throughput and ETA (stderr, no dependencies)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO


def _clock(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class ProgressBar:
    """`[#####-----] 120/400 pairs | 8.3 pairs/s | ETA 0:34 | invalid 2 | skipped 1`.

    `update(n, **counters)` advances by n items; counters are shown after the ETA. Rate and ETA
    use the time since the first update (so the first call's compile time is excluded from the
    rate once later items arrive). Redraws at most every `min_interval` seconds; on a
    non-terminal stream (a log file) it writes one line per redraw, at most every
    `log_interval` seconds, instead of rewriting in place. `clock`: seconds, monotonic (a fake
    one in tests).
    """

    def __init__(
        self,
        total: int | None,
        unit: str = "pairs",
        *,
        stream: TextIO | None = None,
        width: int = 24,
        min_interval: float = 0.5,
        log_interval: float = 10.0,
        enabled: bool = True,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.total = total
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.min_interval = min_interval
        self.enabled = enabled
        self.count = 0
        self._now = clock
        self.counters: dict[str, int] = {}
        self._start = self._now()
        self._first: tuple[float, int] | None = None
        self._last_draw = 0.0
        self._drawn: tuple[int, dict[str, int]] | None = None
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        if not self._tty:
            self.min_interval = max(min_interval, log_interval)

    def rate(self) -> float:
        """Items per second since the first update (0 before two updates)."""
        if self._first is None:
            return 0.0
        t0, n0 = self._first
        dt = self._now() - t0
        return (self.count - n0) / dt if dt > 0 and self.count > n0 else 0.0

    def line(self) -> str:
        rate = self.rate()
        if self.total:
            frac = min(1.0, self.count / self.total)
            filled = int(round(frac * self.width))
            bar = "[" + "#" * filled + "-" * (self.width - filled) + "] "
            done = f"{self.count}/{self.total} {self.unit}"
            eta = _clock((self.total - self.count) / rate) if rate > 0 else "?"
        else:
            bar, done, eta = "", f"{self.count} {self.unit}", "?"
        parts = [bar + done, f"{rate:.1f} {self.unit}/s", f"ETA {eta}"]
        parts += [f"{k} {v}" for k, v in self.counters.items()]
        parts.append(f"elapsed {_clock(self._now() - self._start)}")
        return " | ".join(parts)

    def update(self, n: int = 1, **counters: int) -> None:
        now = self._now()
        if self._first is None:
            self._first = (now, self.count + n)
        self.count += n
        self.counters.update(counters)
        if self.enabled and (now - self._last_draw >= self.min_interval or self._done()):
            self._draw()
            self._last_draw = now

    def _done(self) -> bool:
        return self.total is not None and self.count >= self.total

    def _draw(self) -> None:
        self._drawn = (self.count, dict(self.counters))
        if self._tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Draw the final state (unless already shown) and end the line."""
        if self.enabled:
            if self._drawn != (self.count, self.counters):
                self._draw()
            if self._tty:
                self.stream.write("\n")
            self.stream.flush()
