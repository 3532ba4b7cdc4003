"""Progress display for long renders: stage, overall fraction and time left.

Three modes, chosen when a render starts:

* **terminal** (stdout is a TTY): Mitsuba's progress bar (``mi.logger().log_progress``), one line
  rewritten in place; :meth:`Progress.done` ends that line, so what prints next starts on its own line;
* **Jupyter** (an IPython kernel is loaded): Mitsuba's widget bar, through the same call;
* **plain lines** (a log file, CI): one line when a stage starts and at every quarter of it, instead
  of hundreds of carriage-return updates.

The overall fraction counts the stages already finished (each stage a share of the work given by the
integrator's stage list, equal shares otherwise) plus the current stage's fraction. A listed stage
that a render turns out not to need (e.g. the glossy stages of a Lambertian scene) is dropped with
:meth:`Progress.skip` as soon as that is known, so the fraction ends at 100 % and never steps back.
The estimate of the time left extrapolates the current stage from its own rate and adds the stages
still to come at the mean time per stage so far. Updates are throttled, so reporting never costs
measurable time. :func:`set_quiet` silences everything (CLI ``--quiet``).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

import mitsuba as mi

_QUIET = False
#: Fractions of a stage at which the plain-lines mode prints a line.
LINE_MARKS = (0.25, 0.5, 0.75)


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


def display_mode() -> str:
    """"quiet", "widget" (Jupyter), "bar" (terminal) or "lines" (anything else)."""
    if _QUIET:
        return "quiet"
    if "ipykernel" in sys.modules:
        return "widget"
    try:
        return "bar" if sys.stdout.isatty() else "lines"
    except (AttributeError, ValueError):
        return "lines"


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 60}:{s % 60:02d}" if s >= 60 else f"{s} s"


class Progress:
    """Per-render progress: ``update(stage, fraction)`` shows the stage, the overall fraction and the
    time left.

    ``stages``: the render's stages in order (names as passed to :meth:`update`), optionally with
    weights ``{name: share}``; a stage not listed counts as one more equal share. Nothing is shown
    before the render has run ``delay`` seconds, so short renders stay silent.
    """

    def __init__(self, label: str = "lightslice", stages: Sequence[str] | dict[str, float] = (),
                 delay: float = 2.0, interval: float = 0.25) -> None:
        self.label = label
        self.start = time.perf_counter()
        self.delay = delay
        self.interval = interval
        self.mode = display_mode()
        self.weights = dict(stages) if isinstance(stages, dict) else {s: 1.0 for s in stages}
        self._last = 0.0
        self._shown = False
        self._stage: str | None = None
        self._stage_start = self.start
        self._finished: list[tuple[str, float]] = []  # (stage, seconds)
        self._marks: set[float] = set()

    # -- bookkeeping ---------------------------------------------------------------------------
    def _enter(self, stage: str, now: float) -> None:
        if self._stage is not None:
            self._finished.append((self._stage, now - self._stage_start))
        self._stage, self._stage_start, self._marks = stage, now, set()
        self.weights.setdefault(stage, 1.0 if not self.weights else min(self.weights.values()))

    def overall(self, fraction: float) -> float:
        """Share of the render's work done: finished stages plus ``fraction`` of the current one."""
        total = sum(self.weights.values()) or 1.0
        done = sum(self.weights.get(s, 0.0) for s, _ in self._finished)
        return min(1.0, (done + fraction * self.weights.get(self._stage, 0.0)) / total)

    def eta(self, fraction: float, now: float) -> float | None:
        """Seconds left: the current stage at its own rate, later stages at the mean rate per share."""
        in_stage = now - self._stage_start
        if fraction <= 0.02 or in_stage < 0.5:
            return None
        left = in_stage * (1.0 - fraction) / fraction
        seen = {s for s, _ in self._finished} | {self._stage}
        later = sum(w for s, w in self.weights.items() if s not in seen)
        done_w = sum(self.weights.get(s, 0.0) for s, _ in self._finished)
        done_w += fraction * self.weights[self._stage]
        if later > 0 and done_w > 0:
            left += (now - self.start) / done_w * later
        return left

    def skip(self, stages: Sequence[str]) -> None:
        """Drop listed stages that this render will not run (before they start)."""
        seen = {s for s, _ in self._finished} | {self._stage}
        for s in stages:
            if s not in seen:
                self.weights.pop(s, None)

    # -- display -------------------------------------------------------------------------------
    def __call__(self, stage: str, fraction: float) -> None:
        self.update(stage, fraction)

    def update(self, stage: str, fraction: float) -> None:
        if self.mode == "quiet":
            return
        now = time.perf_counter()
        if stage != self._stage:
            self._enter(stage, now)
        fraction = min(max(float(fraction), 0.0), 1.0)
        elapsed = now - self.start
        if elapsed < self.delay:
            return
        if self.mode == "lines":
            mark = max((m for m in (0.0, *LINE_MARKS, 1.0) if fraction >= m), default=0.0)
            if mark in self._marks:
                return
            self._marks.add(mark)
            self._shown = True
            print(self._text(stage, fraction, now), flush=True)
            return
        if now - self._last < self.interval and fraction < 1.0:
            return
        self._last = now
        self._shown = True
        mi.logger().log_progress(self.overall(fraction), f"{self.label}: {stage}",
                                 self._text(stage, fraction, now), "", None)

    def _text(self, stage: str, fraction: float, now: float) -> str:
        eta = self.eta(fraction, now)
        left = f", about {_clock(eta)} left" if eta is not None and fraction < 1.0 else ""
        overall = 100 * self.overall(fraction)
        clock = _clock(now - self.start)
        return f"{self.label}: {stage} {100 * fraction:3.0f}% (overall {overall:3.0f}%, {clock}{left})"

    def done(self) -> None:
        if not self._shown or self.mode == "quiet":
            return
        total = _clock(time.perf_counter() - self.start)
        if self.mode == "lines":
            print(f"{self.label}: done in {total}", flush=True)
            return
        mi.logger().log_progress(1.0, self.label, f"{self.label}: done in {total}", "", None)
        if self.mode == "bar":
            sys.stdout.flush()
            sys.stdout.write("\n")  # end the bar's line: what prints next starts on its own
            sys.stdout.flush()
