"""Progress of a counted job (dataset steps, train steps, episodes): rate and ETA.

On a terminal the line is redrawn in place as a bar; anywhere else (CI logs, `nohup` files)
each update is one plain absl log line, so logs stay greppable:

    p = Progress("maze2d-medium", total=2_000_000, unit="steps")
    for done in ...:
        p.update(done)
    p.close()

The bar and the log line carry the same facts: done / total, the rate since the first update
and the time left at that rate.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

from absl import logging

__all__ = ["Progress", "format_duration"]

_BAR_WIDTH = 24


def format_duration(seconds: float) -> str:
    """`seconds` as "12s", "3m05s" or "2h07m" ("?" when not finite or negative)."""
    if not seconds >= 0 or seconds == float("inf"):
        return "?"
    s = round(seconds)
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


class Progress:
    """Rate and ETA of a job of `total` units, as a terminal bar or plain log lines.

    Args:
      label: what is counted, printed first (e.g. the dataset name).
      total: units of the whole job (> 0).
      unit: the unit's name in the line ("steps", "episodes").
      start: units already done before this process (a resumed run); the rate counts only
        the units done here.
      stream: where the bar is drawn (default sys.stderr). The bar is used only when
        `stream.isatty()` is true; otherwise each update is a log line.
      log: the plain-line writer (default absl `logging.info`); takes a %-format and args.
      clock: seconds since an arbitrary origin (default `time.perf_counter`; tests pass
        their own).
      t0: the `clock()` time the job started (default: now), for a bar made after the job
        began.
    """

    def __init__(
        self,
        label: str,
        total: int,
        unit: str = "steps",
        *,
        start: int = 0,
        stream: TextIO | None = None,
        log: Callable[..., None] | None = None,
        clock: Callable[[], float] = time.perf_counter,
        t0: float | None = None,
    ):
        if total <= 0:
            raise ValueError(f"Progress total must be > 0; got {total} for {label!r}.")
        if not 0 <= start <= total:
            raise ValueError(f"Progress start must be in [0, {total}]; got {start}.")
        self.label, self.total, self.unit, self.start = label, int(total), unit, int(start)
        self._stream = sys.stderr if stream is None else stream
        self._log = logging.info if log is None else log
        self._clock = clock
        self._t0 = clock() if t0 is None else float(t0)
        isatty = getattr(self._stream, "isatty", None)
        self.tty = bool(isatty()) if callable(isatty) else False
        self._drawn = False
        self.done = self.start  # units done so far (the last `update`).

    def rate(self, done: int) -> float:
        """Units per second since construction (0 before any time passed)."""
        elapsed = self._clock() - self._t0
        return (done - self.start) / elapsed if elapsed > 0 else 0.0

    def line(self, done: int, extra: str = "") -> str:
        """The status text for `done` units: "label: done/total unit (rate/s, ETA t)"."""
        rate = self.rate(done)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        text = (
            f"{self.label}: {done}/{self.total} {self.unit} "
            f"({rate:.3g} {self.unit}/s, ETA {format_duration(eta)})"
        )
        return f"{text} {extra}".rstrip()

    def update(self, done: int, extra: str = "") -> str:
        """Reports `done` units (with `extra` text appended); returns the status text."""
        self.done = int(done)
        text = self.line(done, extra)
        if self.tty:
            frac = min(max(done / self.total, 0.0), 1.0)
            filled = round(frac * _BAR_WIDTH)
            bar = "#" * filled + "-" * (_BAR_WIDTH - filled)
            self._stream.write(f"\r[{bar}] {100 * frac:5.1f}% {text}\x1b[K")
            self._stream.flush()
            self._drawn = True
        else:
            self._log("%s", text)
        return text

    def advance(self, units: int, extra: str = "") -> str:
        """Reports `units` more done than the last update; returns the status text."""
        return self.update(self.done + units, extra)

    def close(self) -> None:
        """Ends the bar's line on a terminal (no-op for log lines)."""
        if self.tty and self._drawn:
            self._stream.write("\n")
            self._stream.flush()
            self._drawn = False
