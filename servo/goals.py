"""What the loop servos to: a fixed desired spot, or a path followed at constant speed.

A goal gives, at time ``t_rel_s`` since it started, the desired pixel in each camera of the
mode. Paths are drawn in one camera (the *lead*); the other camera's desired points come
matched vertex by vertex, and both advance at the same fraction of each segment so the pair
stays epipolar-consistent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

__all__ = ["Goal", "PathGoal", "PointGoal", "resample_polyline"]


class Goal(Protocol):
    cameras: tuple[str, ...]

    def desired(self, t_rel_s: float, spots: dict[str, np.ndarray | None]
                ) -> dict[str, np.ndarray]: ...

    def finished(self, t_rel_s: float) -> bool: ...


@dataclass
class PointGoal:
    """A desired spot, in pixels per camera."""

    pixels: dict[str, np.ndarray]
    cameras: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        self.pixels = {c: np.asarray(p, float) for c, p in self.pixels.items()}
        self.cameras = tuple(self.pixels)

    def desired(self, t_rel_s: float, spots) -> dict[str, np.ndarray]:
        return self.pixels

    def finished(self, t_rel_s: float) -> bool:
        return True


def resample_polyline(points_px: np.ndarray, step_px: float) -> np.ndarray:
    """Points (M, 2) every ``step_px`` of arc length along a polyline (N, 2), ends kept."""
    p = np.asarray(points_px, float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] == 0:
        return p[:1]
    n = max(2, int(math.ceil(s[-1] / step_px)) + 1)
    si = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(si, s, p[:, 0]), np.interp(si, s, p[:, 1])])


@dataclass
class PathGoal:
    """Follow a polyline at ``speed_px_s`` along the lead camera's path.

    Parameters
    ----------
    paths : camera -> (N, 2) vertices; all cameras have the same N (matched vertices).
    speed_px_s : spot speed along the lead camera's path.
    lead : the camera the path was drawn in (arc length is measured there).
    lookahead_s : the desired point is taken this far ahead so that a proportional law
        (which lags by ``1 / gain``) follows the path instead of trailing it; use 1 / gain.
    """

    paths: dict[str, np.ndarray]
    speed_px_s: float
    lead: str = "left"
    lookahead_s: float = 0.0
    cameras: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed_px_s) and self.speed_px_s > 0):
            raise ValueError(f"speed_px_s must be positive and finite, got {self.speed_px_s!r}")
        self.paths = {c: np.asarray(p, float) for c, p in self.paths.items()}
        n = {len(p) for p in self.paths.values()}
        if len(n) != 1 or n.pop() < 2:
            raise ValueError("paths must have the same number (>= 2) of vertices per camera")
        if self.lead not in self.paths:
            raise ValueError(f"lead camera {self.lead!r} has no path")
        lead = self.paths[self.lead]
        self._s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lead, axis=0),
                                                                  axis=1))])
        self.length_px = float(self._s[-1])
        self.duration_s = self.length_px / self.speed_px_s
        self.cameras = tuple(self.paths)

    def point_at(self, s_px: float) -> dict[str, np.ndarray]:
        """Desired pixels at arc length ``s_px`` (clamped to the path) along the lead path."""
        s = min(max(s_px, 0.0), self.length_px)
        i = int(np.searchsorted(self._s, s, side="right") - 1)
        i = min(i, len(self._s) - 2)
        seg = self._s[i + 1] - self._s[i]
        f = 0.0 if seg == 0 else (s - self._s[i]) / seg
        return {c: p[i] + f * (p[i + 1] - p[i]) for c, p in self.paths.items()}

    def desired(self, t_rel_s: float, spots) -> dict[str, np.ndarray]:
        return self.point_at(self.speed_px_s * (t_rel_s + self.lookahead_s))

    def finished(self, t_rel_s: float) -> bool:
        return t_rel_s >= self.duration_s
