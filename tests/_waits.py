"""Polling for a condition in tests that drive a running console."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_for(pred: Callable[[], T], timeout_s: float = 15.0, what: str = "condition", *,
             interval_s: float = 0.01) -> T:
    """``pred()``'s first truthy value, polled every ``interval_s``; AssertionError naming
    ``what`` after ``timeout_s``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        v = pred()
        if v:
            return v
        time.sleep(interval_s)
    raise AssertionError(f"{what}: not met in {timeout_s} s")


def api_state(client, headers: dict) -> dict:
    """``GET /api/state`` through a TestClient (200 asserted)."""
    r = client.get("/api/state", headers=headers)
    assert r.status_code == 200, r.text
    return r.json()


def wait_api_state(client, pred: Callable[[dict], object], *, headers: dict,
                   timeout_s: float = 15.0, interval_s: float = 0.05) -> dict:
    """The first ``GET /api/state`` for which ``pred(state)`` holds, polled every
    ``interval_s``; AssertionError with the last state after ``timeout_s``."""
    t0 = time.monotonic()
    while True:
        s = api_state(client, headers)
        if pred(s):
            return s
        if time.monotonic() - t0 >= timeout_s:
            raise AssertionError(f"condition not met in {timeout_s} s; last state {s}")
        time.sleep(interval_s)
