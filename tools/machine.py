"""What the machine itself does to a timing benchmark: CPU steal and an empty loop's jitter.

On a virtual machine the hypervisor may run other guests on the host's cores while ours
wait: the guest's ``steal`` time (``/proc/stat``). No priority inside the guest gets that
time back, so every timing figure of the benchmarks is read next to it.

:class:`StealMeter` measures the steal fraction over a run; :func:`empty_loop_intervals`
runs the servo loop's schedule with nothing in it (sleep to the next period's deadline, at
the loop's priority) and reports its step intervals, the floor that no loop code can go
below on this machine at this moment (``python -m tools.loop_benchmark --floor``).
"""

from __future__ import annotations

import os
import time

import numpy as np

__all__ = ["StealMeter", "cpu_times", "empty_loop_intervals"]


def cpu_times() -> tuple[int, int] | None:
    """``(steal, total)`` jiffies of all CPUs since boot, from ``/proc/stat``; None where
    the file does not exist (not Linux)."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    # cpu user nice system idle iowait irq softirq steal [guest guest_nice]: guest time is
    # already counted in user and nice.
    ticks = [int(x) for x in fields[1:9]]
    return ticks[7], sum(ticks)


class StealMeter:
    """The share of CPU time the hypervisor took between :meth:`start` and :meth:`stop`."""

    def __init__(self) -> None:
        self._t0 = None
        self.fraction: float | None = None

    def start(self) -> StealMeter:
        self._t0 = cpu_times()
        return self

    def stop(self) -> float | None:
        """The steal fraction (0-1) since :meth:`start`; None where it cannot be read."""
        t1 = cpu_times()
        if self._t0 is None or t1 is None or t1[1] <= self._t0[1]:
            self.fraction = None
        else:
            self.fraction = (t1[0] - self._t0[0]) / (t1[1] - self._t0[1])
        return self.fraction

    def percent(self) -> float | None:
        return None if self.fraction is None else round(100.0 * self.fraction, 1)


def empty_loop_intervals(seconds: float, *, period_s: float = 0.002,
                         fifo_priority: int = 10) -> dict:
    """Run an empty loop on the servo loop's schedule (sleep to each period's deadline) at
    ``SCHED_FIFO`` ``fifo_priority`` where permitted, in the calling process, and return
    its step intervals: ``{priority, steps_per_s, interval_p50_ms, interval_p99_ms,
    interval_max_ms, over_5ms, over_10ms}``. Call it in a process of its own: it changes
    the caller's scheduling policy."""
    priority = "normal"
    if fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            priority = f"SCHED_FIFO {fifo_priority}"
        except (AttributeError, OSError) as exc:
            priority = f"normal (SCHED_FIFO: {exc})"
    stamps = []
    next_t = time.perf_counter()
    end = next_t + seconds
    while True:
        now = time.perf_counter()
        if now > end:
            break
        stamps.append(now)
        next_t += period_s
        delay = next_t - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    dt_ms = np.diff(stamps) * 1e3
    return {"priority": priority,
            "steps_per_s": round(len(dt_ms) / (stamps[-1] - stamps[0]), 1),
            "interval_p50_ms": round(float(np.percentile(dt_ms, 50)), 3),
            "interval_p99_ms": round(float(np.percentile(dt_ms, 99)), 3),
            "interval_max_ms": round(float(dt_ms.max()), 2),
            "over_5ms": int((dt_ms > 5).sum()), "over_10ms": int((dt_ms > 10).sum())}
