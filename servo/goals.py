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

__all__ = ["Goal", "LeadGoal", "PathGoal", "PointGoal", "goal_pixels", "resample_polyline",
           "tracking_error_px"]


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


def distance_to_polyline_px(polyline_px: np.ndarray, uv_px: np.ndarray) -> float:
    """Shortest distance (px) from a point (2,) to a polyline (N, 2)."""
    p = np.asarray(polyline_px, float)
    a, b = p[:-1], p[1:]
    ab = b - a
    den = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", np.asarray(uv_px) - a, ab) / np.where(den > 0, den, 1),
                0.0, 1.0)
    closest = a + t[:, None] * ab
    return float(np.min(np.linalg.norm(closest - uv_px, axis=1)))


def _project_on_line(line: np.ndarray, uv: np.ndarray) -> np.ndarray:
    a, b, c = line
    d = a * uv[0] + b * uv[1] + c
    return np.array([uv[0] - d * a, uv[1] - d * b])


@dataclass
class LeadGoal:
    """A goal set in one (lead) camera, with the follower camera's desired spot refined by
    the laser itself so the pair stays epipolar-consistent.

    Far from the goal the follower aims at its stereo match (``inner``'s follower pixels, from
    :func:`servo.matching.match_along_epipolar`), which keeps both image paths straight. As
    the lead error falls under ``refine_px`` the follower's desired pixel slides (linearly in
    the lead error) to the projection of its current spot onto the epipolar line
    (``F_lead_follower``) of the lead's desired pixel: that asks only that the spot lie on
    the lead's line of sight, which is what "the same 3D point" means. A match error along
    the line (a depth error) then cannot leave the two images fighting in an equilibrium
    away from the goal, and both errors vanish when the lead error does. Paths are refined
    only at their end point.

    Parameters
    ----------
    inner : goal with pixels for both cameras (``PointGoal`` or ``PathGoal``); the follower's
        are the stereo matches.
    lead, follower : camera names.
    F_lead_follower : (3, 3), ``p_follower^T F p_lead = 0``, pixels.
    refine_px : lead error under which the follower target is refined.
    """

    inner: PointGoal | PathGoal
    lead: str
    follower: str
    F_lead_follower: np.ndarray
    refine_px: float = 20.0
    cameras: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        missing = {self.lead, self.follower} - set(self.inner.cameras)
        if missing:
            raise ValueError(f"inner goal has no pixels for camera(s) {sorted(missing)}")
        self.cameras = (self.lead, self.follower)

    def desired(self, t_rel_s: float, spots: dict[str, np.ndarray | None]
                ) -> dict[str, np.ndarray]:
        want = self.inner.desired(t_rel_s, spots)
        lead_px, follow = want[self.lead], want[self.follower]
        lead_seen, seen = spots.get(self.lead), spots.get(self.follower)
        # While a path is still running the matched follower path is used as is (refining
        # on the moving spot would bend the follow); at its end point the pair is refined.
        if lead_seen is not None and seen is not None and self.inner.finished(t_rel_s):
            weight = 1.0 - np.hypot(*(np.asarray(lead_seen) - lead_px)) / self.refine_px
            if weight > 0:
                line = self.F_lead_follower @ np.array([lead_px[0], lead_px[1], 1.0])
                refined = _project_on_line(line / np.hypot(line[0], line[1]),
                                           np.asarray(seen, float))
                follow = follow + weight * (refined - follow)
        return {self.lead: lead_px, self.follower: follow}

    def finished(self, t_rel_s: float) -> bool:
        return self.inner.finished(t_rel_s)


def goal_pixels(goal: Goal) -> dict[str, np.ndarray]:
    """Every pixel a goal may ask for, per camera: (N, 2) (a point: N = 1; a path: its
    vertices). For no-fire-zone checks."""
    inner = goal.inner if isinstance(goal, LeadGoal) else goal
    if isinstance(inner, PathGoal):
        return dict(inner.paths)
    if isinstance(inner, PointGoal):
        return {c: p.reshape(1, 2) for c, p in inner.pixels.items()}
    raise TypeError(f"unknown goal type {type(goal).__name__}")


def tracking_error_px(goal: Goal, t_rel_s: float, spots: dict[str, np.ndarray],
                      desired: dict[str, np.ndarray]) -> dict[str, float]:
    """How far the spot is from where the goal wants it, per camera (px): the distance to
    the desired pixel for a point (and at a path's end), to the path itself while a path is
    being followed (the desired point runs ahead of the spot by design, see
    :class:`PathGoal`)."""
    inner = goal.inner if isinstance(goal, LeadGoal) else goal
    if isinstance(inner, PathGoal) and not inner.finished(t_rel_s):
        return {c: distance_to_polyline_px(inner.paths[c], spots[c]) for c in desired}
    return {c: float(np.hypot(*(spots[c] - desired[c]))) for c in desired}
