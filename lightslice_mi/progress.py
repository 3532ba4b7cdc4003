"""Progress display for long renders, through Mitsuba's logger.

``mi.logger().log_progress`` drives both the terminal bar and the Jupyter widget bar; updates are
throttled so that reporting never costs measurable time. :func:`set_quiet` silences it (CLI ``--quiet``).
"""

from __future__ import annotations

import time

import mitsuba as mi

_QUIET = False


def set_quiet(quiet: bool) -> None:
    """Silence (or re-enable) progress bars and info messages of this package."""
    global _QUIET
    _QUIET = bool(quiet)


def is_quiet() -> bool:
    return _QUIET


def info(message: str) -> None:
    """Log an info line (suppressed when quiet)."""
    if not _QUIET:
        mi.Log(mi.LogLevel.Info, message)


def warn(message: str) -> None:
    """Log a warning (never suppressed: warnings tell the user the result may not be what they think)."""
    mi.Log(mi.LogLevel.Warn, message)


class Progress:
    """Per-render progress: ``update(stage, fraction)`` shows "stage" and an overall bar.

    The bar only appears once a render has run for ``delay`` seconds, so short renders stay silent.
    """

    def __init__(self, label: str = "lightslice", delay: float = 2.0, interval: float = 0.25) -> None:
        self.label = label
        self.start = time.perf_counter()
        self.delay = delay
        self.interval = interval
        self._last = 0.0
        self._shown = False

    def update(self, stage: str, fraction: float) -> None:
        if _QUIET:
            return
        now = time.perf_counter()
        elapsed = now - self.start
        if elapsed < self.delay or (now - self._last < self.interval and fraction < 1.0):
            return
        self._last = now
        self._shown = True
        fraction = min(max(float(fraction), 0.0), 1.0)
        line = f"{self.label}: {stage} {100 * fraction:5.1f}% ({elapsed:.1f} s)"
        mi.logger().log_progress(fraction, f"{self.label}: {stage}", line, "", None)

    def done(self) -> None:
        if self._shown and not _QUIET:
            mi.logger().log_progress(1.0, self.label, f"{self.label}: done", "", None)
