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
