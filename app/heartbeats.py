"""Heartbeat gaps as the server sees them (the operator-presence link's health).

The page's presence worker sends a heartbeat every 100 ms; the interlock drops the laser to
STANDBY 300 ms after the last one. :class:`HeartbeatMonitor` records when each heartbeat
reaches the server and reports the gaps between consecutive ones, so the link's health is
measured where it matters (not in the browser, whose own timers may be the problem).
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

__all__ = ["HeartbeatMonitor"]


class HeartbeatMonitor:
    """Arrival times of heartbeats and the gaps between them.

    Parameters
    ----------
    max_gaps : how many recent gaps are kept (6000: ten minutes at 10 Hz).
    clock : ``() -> s``, the time base (``time.monotonic``, the console loop's clock).
    """

    def __init__(self, max_gaps: int = 6000, clock=time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._gaps: deque[tuple[float, float]] = deque(maxlen=max_gaps)  # (arrival_s, gap_s)
        self._last_s: float | None = None

    def beat(self, *, at_s: float | None = None) -> None:
        """A heartbeat arrived at ``at_s`` (the clock's time; now if None)."""
        now = self._clock() if at_s is None else min(at_s, self._clock())
        with self._lock:
            if self._last_s is not None:
                now = max(now, self._last_s)  # two clients' beats may cross on the way
                self._gaps.append((now, now - self._last_s))
            self._last_s = now

    def restart(self) -> None:
        """The operator's client went away: the next heartbeat starts a new series (the
        time in between is not a gap of the link)."""
        with self._lock:
            self._last_s = None

    def summary(self, *, since_s: float | None = None, window_s: float | None = 10.0) -> dict:
        """Gap statistics (ms) over heartbeats that arrived after ``since_s`` (loop clock),
        else over the last ``window_s``: ``{n, last_gap_ms, p50_gap_ms, p99_gap_ms,
        max_gap_ms, age_ms}``; the gap figures are null without two heartbeats, ``age_ms``
        (time since the last heartbeat) is null without one."""
        now = self._clock()
        with self._lock:
            last = self._last_s
            cut = since_s if since_s is not None else (
                now - window_s if window_s is not None else -np.inf)
            gaps = np.array([g for t, g in self._gaps if t > cut]) * 1e3
        out: dict = {"n": int(len(gaps)), "age_ms": None if last is None
                     else round((now - last) * 1e3, 1)}
        if len(gaps):
            out.update(last_gap_ms=round(float(gaps[-1]), 1),
                       p50_gap_ms=round(float(np.percentile(gaps, 50)), 1),
                       p99_gap_ms=round(float(np.percentile(gaps, 99)), 1),
                       max_gap_ms=round(float(gaps.max()), 1))
        else:
            out.update(last_gap_ms=None, p50_gap_ms=None, p99_gap_ms=None, max_gap_ms=None)
        return out
