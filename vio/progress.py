"""Progress of long work: a bar on a terminal, a log line every few seconds otherwise.

One helper for every long stage (running a sequence, rendering, building a reference), so that a log file
gets a readable line every ``interval_s`` seconds instead of hundreds of ``\\r`` updates::

    with Progress(total=len(frames), desc="matching", unit="pair") as bar:
        for f in frames:
            ...
            bar.update(1, status="12.3 pairs/s")

On a terminal (stderr is a TTY, or ``VIO_PROGRESS=1``) it is a ``tqdm`` bar; otherwise each line is logged at
INFO through ``logging.getLogger("vio.progress")``: ``matching: 120/3527 (3 %), 14.2 pair/s, ETA 4 min 0 s``.
``enabled=False`` makes it silent (the work is still counted, so ``rate`` stays available).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from typing import Any

log = logging.getLogger("vio.progress")


def is_terminal() -> bool:
    """Whether progress bars are wanted: stderr is a terminal, or ``VIO_PROGRESS=1`` asks for them."""
    if os.environ.get("VIO_PROGRESS", "") == "1":
        return True
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def format_duration(seconds: float) -> str:
    """``42 s``, ``4 min 0 s``, ``1 h 05 min``."""
    if not seconds == seconds or seconds < 0:   # NaN or negative
        return "?"
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


class Progress:
    """Counts work done out of ``total`` (``None``: unknown) and reports it (see the module docstring)."""

    def __init__(self, total: int | None, desc: str, unit: str = "item", *, enabled: bool = True,
                 interval_s: float = 5.0, bar: bool | None = None) -> None:
        self.total = None if total is None else int(total)
        self.desc = desc
        self.unit = unit
        self.enabled = enabled
        self.interval_s = float(interval_s)
        self.n = 0
        self.status = ""
        self.t0 = time.perf_counter()
        self._last_log = self.t0
        self._bar: Any = None
        if enabled and (is_terminal() if bar is None else bar):
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True,
                             mininterval=0.5)

    # ------------------------------------------------------------------------------------------
    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.t0

    @property
    def rate(self) -> float:
        """Items per second so far."""
        e = self.elapsed_s
        return self.n / e if e > 0 else 0.0

    @property
    def eta_s(self) -> float:
        """Seconds left at the rate so far (NaN when unknown)."""
        if self.total is None or self.n == 0:
            return float("nan")
        return max(self.total - self.n, 0) / self.rate if self.rate > 0 else float("nan")

    def line(self) -> str:
        """The text of one log line."""
        if self.total:
            done = f"{self.n}/{self.total} ({100.0 * self.n / self.total:.0f} %)"
        else:
            done = f"{self.n}"
        parts = [f"{self.desc}: {done}", f"{self.rate:.1f} {self.unit}/s"]
        if self.total and self.n < self.total:
            parts.append(f"ETA {format_duration(self.eta_s)}")
        if self.status:
            parts.append(self.status)
        return ", ".join(parts)

    def update(self, n: int = 1, status: str | None = None) -> None:
        """``n`` more items done; ``status`` replaces the trailing text (e.g. a real-time factor)."""
        self.n += int(n)
        if status is not None:
            self.status = status
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(n)
            if status is not None:
                self._bar.set_postfix_str(status, refresh=False)
            return
        now = time.perf_counter()
        if now - self._last_log >= self.interval_s:
            self._last_log = now
            log.info("%s", self.line())

    def close(self) -> None:
        """Close the bar; without one, log a last line when the work took longer than one interval."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.enabled and self.elapsed_s >= self.interval_s:
            log.info("%s, done in %s", self.line(), format_duration(self.elapsed_s))
        self.enabled = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
