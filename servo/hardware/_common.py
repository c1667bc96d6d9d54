"""Small helpers shared by the backends (argument checks, counters)."""

from __future__ import annotations

import math
import threading

import numpy as np

from servo.devices import CameraStats

__all__ = ["StatsCounter", "axis_gains", "axis_signs", "check_optional_positive",
           "check_positive", "per_axis"]


def check_positive(name: str, value: float) -> float:
    """``value`` as a float, or ``ValueError`` naming ``name`` when it is not finite and > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


def check_optional_positive(name: str, value: float | None) -> float | None:
    return None if value is None else check_positive(name, value)


def per_axis(name: str, value: object) -> np.ndarray:
    """A scalar or a (tip, tilt) pair as a finite (2,) float array."""
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (2,)).copy()
    except (TypeError, ValueError):
        raise ValueError(f"{name}: a number or a (tip, tilt) pair, got {value!r}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite, got {value!r}")
    return arr


def axis_gains(name: str, value: object, *, positive: bool) -> np.ndarray:
    """Per-axis scale factors (2,): non-zero, and > 0 when ``positive`` (sign separate)."""
    arr = per_axis(name, value)
    if positive and np.any(arr <= 0.0):
        raise ValueError(f"{name}: must be positive (the sign is separate), got {value!r}")
    if np.any(arr == 0.0):
        raise ValueError(f"{name}: must be non-zero, got {value!r}")
    return arr


def axis_signs(value: object) -> np.ndarray:
    """Per-axis signs (2,), each +1 or -1."""
    arr = per_axis("sign", value)
    if not np.all(np.isin(arr, (-1.0, 1.0))):
        raise ValueError(f"sign: +1 or -1 per axis, got {value!r}")
    return arr


class StatsCounter:
    """Thread-safe frame/dropped/late counters of one camera (a backend's :meth:`stats`)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.frames = 0
        self.dropped = 0
        self.late = 0

    def add(self, *, frames: int = 0, dropped: int = 0, late: int = 0) -> None:
        with self._lock:
            self.frames += frames
            self.dropped += dropped
            self.late += late

    def snapshot(self) -> CameraStats:
        with self._lock:
            return CameraStats(frames=self.frames, dropped=self.dropped, late=self.late)
