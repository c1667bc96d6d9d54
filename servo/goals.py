"""What the loop servos to: a fixed desired spot, or a path followed at constant speed.

A goal gives, at time ``t_rel_s`` since it started, the desired pixel in each camera of the
mode, and the velocity of that pixel (px/s; zero for a point), which the loop feeds
forward to the control law. Paths are drawn in one camera (the *lead*); the other
camera's desired points come matched vertex by vertex, and both advance at the same fraction
of each segment so the pair stays epipolar-consistent.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .timing import DEFAULT_MAX_RATE_RAD_S, MirrorLimits, SpeedProfile

#: Smallest image displacement per rad of a mirror axis on the Table II bench (left camera,
#: :func:`servo.timing.image_gain_px_per_rad`): the default scale of a path's limits.
DEFAULT_PX_PER_RAD = 1470.0

__all__ = ["DEFAULT_PX_PER_RAD", "Goal", "LeadGoal", "PathGoal", "PointGoal", "desired_velocity",
           "goal_pixels", "resample_polyline", "tracking_error_px", "unwrap_goal"]


class Goal(Protocol):
    cameras: tuple[str, ...]

    def desired(self, t_rel_s: float, spots: dict[str, np.ndarray | None]
                ) -> dict[str, np.ndarray]: ...

    def finished(self, t_rel_s: float) -> bool: ...

    # Optional: ``desired_velocity(t_rel_s) -> {camera: (2,) px/s}``, the velocity of the
    # desired pixels, fed forward by the loop (zero when a goal does not give it).


def desired_velocity(goal: Goal, t_rel_s: float) -> dict[str, np.ndarray]:
    """The goal's desired pixel velocity per camera (px/s); zeros when it gives none."""
    f = getattr(goal, "desired_velocity", None)
    if f is None:
        return {c: np.zeros(2) for c in goal.cameras}
    return f(t_rel_s)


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

    def desired_velocity(self, t_rel_s: float) -> dict[str, np.ndarray]:
        return {c: np.zeros(2) for c in self.pixels}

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
    """Follow a polyline along the lead camera's path, at ``speed_px_s`` outside the
    deliberate slow-downs of its speed profile (:mod:`servo.timing`).

    The geometry is followed whatever the speed: the desired point stays on the polyline
    and moves along it by the profile's time law ``s(t)`` (rest at both ends, acceleration
    limited, slowed at each corner to what the mirror can turn within one period). Besides
    the desired pixels, :meth:`desired_velocity` gives their velocity (px/s), which the loop
    feeds forward to the law so that the spot moves with the desired point instead of
    trailing it (:mod:`servo.control`).

    Parameters
    ----------
    paths : camera -> (N, 2) vertices; all cameras have the same N (matched vertices). Every
        camera's desired point advances at the same fraction of each segment as the lead's,
        so a stereo pair of matched vertices stays epipolar-consistent.
    speed_px_s : cruise speed of the spot along the lead camera's path.
    lead : the camera the path was drawn in (arc length is measured there).
    lookahead_s : deprecated (the laws now take the path's velocity): the desired point taken
        this far ahead, for laws without feed-forward; it cuts corners. Leave at 0.
    limits : the mirror's limits in the lead image (:class:`servo.timing.MirrorLimits`);
        default: the Table II bench's driver (:data:`DEFAULT_PX_PER_RAD`).
    segment_speeds_px_s : (N - 1,) cruise speed per segment instead of ``speed_px_s``
        everywhere (see :meth:`on_tissue`).
    """

    paths: dict[str, np.ndarray]
    speed_px_s: float
    lead: str = "left"
    lookahead_s: float = 0.0
    limits: MirrorLimits | None = None
    segment_speeds_px_s: np.ndarray | None = None
    cameras: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed_px_s) and self.speed_px_s > 0):
            raise ValueError(f"speed_px_s must be positive and finite, got {self.speed_px_s!r}")
        if self.lookahead_s:
            warnings.warn("PathGoal.lookahead_s is deprecated: the loop feeds the path's "
                          "velocity forward; a look-ahead cuts corners", DeprecationWarning,
                          stacklevel=3)
        self.paths = {c: np.asarray(p, float) for c, p in self.paths.items()}
        n = {len(p) for p in self.paths.values()}
        if len(n) != 1 or n.pop() < 2:
            raise ValueError("paths must have the same number (>= 2) of vertices per camera")
        if self.lead not in self.paths:
            raise ValueError(f"lead camera {self.lead!r} has no path")
        if self.limits is None:
            self.limits = MirrorLimits.from_rate(DEFAULT_MAX_RATE_RAD_S, DEFAULT_PX_PER_RAD)
        lead = self.paths[self.lead]
        seg = np.linalg.norm(np.diff(lead, axis=0), axis=1)
        self._s = np.concatenate([[0.0], np.cumsum(seg)])
        self._seg = seg
        self.length_px = float(self._s[-1])
        if self.segment_speeds_px_s is None:
            cruise = np.full(len(seg), float(self.speed_px_s))
        else:
            cruise = np.asarray(self.segment_speeds_px_s, float)
            if cruise.shape != seg.shape or not (np.all(np.isfinite(cruise))
                                                 and np.all(cruise > 0)):
                raise ValueError("segment_speeds_px_s must be N - 1 positive finite speeds")
        fastest = float(cruise.max()) if len(cruise) else 0.0
        if fastest > self.limits.max_speed_px_s:
            raise ValueError(f"speed_px_s {fastest:.1f} px/s is above what the mirror can "
                             f"follow ({self.limits.max_speed_px_s:.0f} px/s)")
        self.profile = SpeedProfile(self._s, cruise, self._vertex_caps(lead, seg),
                                    self.limits.accel_px_s2)
        self.duration_s = self.profile.duration_s
        self.cameras = tuple(self.paths)

    def _vertex_caps(self, lead: np.ndarray, seg: np.ndarray) -> np.ndarray:
        """Corner speed at each vertex from the turn of the lead path there (zero-length
        segments skipped)."""
        caps = np.full(len(lead), np.inf)
        d = np.diff(lead, axis=0)
        prev = None
        for i in range(len(seg)):
            if seg[i] <= 0:
                continue
            u = d[i] / seg[i]
            if prev is not None:
                turn = math.atan2(prev[0] * u[1] - prev[1] * u[0], float(prev @ u))
                caps[i] = self.limits.corner_speed_px_s(turn)
            prev = u
        return caps

    @classmethod
    def on_tissue(cls, paths: dict[str, np.ndarray], vertices_mm: np.ndarray,
                  speed_mm_s: float, *, lead: str = "left",
                  limits: MirrorLimits | None = None) -> PathGoal:
        """A path run at ``speed_mm_s`` on the tissue: ``vertices_mm`` (N, 2 or 3) are the
        tissue positions of the vertices (from the stereo pair through the calibration, or
        a nominal scale); each segment's pixel speed is ``speed_mm_s`` times its px/mm."""
        if not (math.isfinite(speed_mm_s) and speed_mm_s > 0):
            raise ValueError(f"speed_mm_s must be positive and finite, got {speed_mm_s!r}")
        lead_px = np.asarray(paths[lead], float)
        mm = np.asarray(vertices_mm, float)
        if mm.ndim != 2 or len(mm) != len(lead_px) or not np.all(np.isfinite(mm)):
            raise ValueError("vertices_mm must give one finite tissue position per vertex")
        seg_px = np.linalg.norm(np.diff(lead_px, axis=0), axis=1)
        seg_mm = np.linalg.norm(np.diff(mm, axis=0), axis=1)
        total_px, total_mm = float(seg_px.sum()), float(seg_mm.sum())
        if total_mm <= 0 or total_px <= 0:
            raise ValueError("the path has no length")
        ratio = np.where(seg_mm > 0, seg_px / np.where(seg_mm > 0, seg_mm, 1.0),
                         total_px / total_mm)
        speeds = speed_mm_s * ratio
        return cls(paths, float(speed_mm_s * total_px / total_mm), lead=lead, limits=limits,
                   segment_speeds_px_s=speeds)

    def _segment(self, s: float) -> tuple[int, float]:
        i = int(np.searchsorted(self._s, s, side="right") - 1)
        i = min(max(i, 0), len(self._s) - 2)
        seg = self._s[i + 1] - self._s[i]
        return i, 0.0 if seg == 0 else (s - self._s[i]) / seg

    def point_at(self, s_px: float) -> dict[str, np.ndarray]:
        """Desired pixels at arc length ``s_px`` (clamped to the path) along the lead path."""
        i, f = self._segment(min(max(s_px, 0.0), self.length_px))
        return {c: p[i] + f * (p[i + 1] - p[i]) for c, p in self.paths.items()}

    def arc_length_at(self, t_rel_s: float) -> float:
        """Arc length (lead px) of the desired point at ``t_rel_s``."""
        return self.profile.at(t_rel_s + self.lookahead_s)[0]

    def desired(self, t_rel_s: float, spots) -> dict[str, np.ndarray]:
        return self.point_at(self.arc_length_at(t_rel_s))

    def desired_velocity(self, t_rel_s: float) -> dict[str, np.ndarray]:
        """Velocity (px/s) of the desired pixels per camera at ``t_rel_s``: the profile's
        speed along the lead segment, the same fraction per second on every camera's."""
        s, v = self.profile.at(t_rel_s + self.lookahead_s)
        i, _ = self._segment(s)
        L = self._seg[i]
        k = 0.0 if L == 0 else v / L
        return {c: k * (p[i + 1] - p[i]) for c, p in self.paths.items()}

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

    def desired_velocity(self, t_rel_s: float) -> dict[str, np.ndarray]:
        """The inner goal's (zero once it is finished, while the end point is refined; but
        a goal anchored to moving tissue still moves with it)."""
        if self.inner.finished(t_rel_s) and not hasattr(self.inner, "anchor"):
            return {c: np.zeros(2) for c in self.cameras}
        v = desired_velocity(self.inner, t_rel_s)
        return {self.lead: v[self.lead], self.follower: v[self.follower]}

    def finished(self, t_rel_s: float) -> bool:
        return self.inner.finished(t_rel_s)


def unwrap_goal(goal: Goal):
    """The point or path goal inside a :class:`LeadGoal` and an anchor
    (:class:`servo.tissue_tracking.AnchoredGoal`), and the anchored goal (or None)."""
    inner = goal.inner if isinstance(goal, LeadGoal) else goal
    anchored = inner if hasattr(inner, "anchor") else None
    return (inner.inner if anchored is not None else inner), anchored


def goal_pixels(goal: Goal) -> dict[str, np.ndarray]:
    """Every pixel a goal may ask for, per camera: (N, 2) (a point: N = 1; a path: its
    vertices), where they are now for a goal anchored to moving tissue. For no-fire-zone
    checks."""
    inner, anchored = unwrap_goal(goal)
    if isinstance(inner, PathGoal):
        out = dict(inner.paths)
    elif isinstance(inner, PointGoal):
        out = {c: p.reshape(1, 2) for c, p in inner.pixels.items()}
    else:
        raise TypeError(f"unknown goal type {type(goal).__name__}")
    return out if anchored is None else anchored.map_pixels(out)


def tracking_error_px(goal: Goal, t_rel_s: float, spots: dict[str, np.ndarray],
                      desired: dict[str, np.ndarray]) -> dict[str, float]:
    """How far the spot is from where the goal wants it, per camera (px): the distance to
    the desired pixel for a point (and at a path's end), to the path itself while a path is
    being followed (the fire tolerance is then about the path, not the moving point)."""
    inner, anchored = unwrap_goal(goal)
    if isinstance(inner, PathGoal) and not inner.finished(t_rel_s):
        paths = inner.paths if anchored is None else anchored.map_pixels(inner.paths)
        return {c: distance_to_polyline_px(paths[c], spots[c]) for c in desired}
    return {c: float(np.hypot(*(spots[c] - desired[c]))) for c in desired}
