"""The server-side heartbeat gap monitor (presence link health), with a fake clock."""

from __future__ import annotations

import pytest

from app.heartbeats import HeartbeatMonitor


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_gaps_between_consecutive_heartbeats():
    clock = FakeClock()
    mon = HeartbeatMonitor(clock=clock)
    assert mon.summary() == {"n": 0, "age_ms": None, "last_gap_ms": None, "p50_gap_ms": None,
                             "p99_gap_ms": None, "max_gap_ms": None}
    gaps = [0.1] * 98 + [0.25, 0.12]
    mon.beat()
    for g in gaps:
        clock.t += g
        mon.beat()
    clock.t += 0.03
    s = mon.summary(window_s=None)
    assert s["n"] == 100 and s["age_ms"] == pytest.approx(30.0)
    assert s["last_gap_ms"] == pytest.approx(120.0) and s["max_gap_ms"] == pytest.approx(250.0)
    assert s["p50_gap_ms"] == pytest.approx(100.0)
    assert 120.0 <= s["p99_gap_ms"] <= 250.0


def test_window_since_and_restart():
    clock = FakeClock()
    mon = HeartbeatMonitor(clock=clock)
    mon.beat()
    clock.t += 2.0  # a slow one, then a steady link
    mon.beat()
    t_steady = clock.t
    for _ in range(50):
        clock.t += 0.1
        mon.beat()
    assert mon.summary(window_s=None)["max_gap_ms"] == pytest.approx(2000.0)
    assert mon.summary(since_s=t_steady)["max_gap_ms"] == pytest.approx(100.0)
    assert mon.summary(window_s=2.95)["n"] == 30
    mon.restart()  # the client went away: the pause is not a gap of the link
    clock.t += 5.0
    mon.beat()
    clock.t += 0.1
    mon.beat()
    assert mon.summary(window_s=1.0) == {**mon.summary(window_s=1.0), "n": 1,
                                         "max_gap_ms": pytest.approx(100.0)}
