"""No-fire zones: polygons drawn on a camera image where the treatment laser must not fire.

A zone belongs to one camera; a pixel is *in* a zone when it lies inside the polygon or on
its boundary (OpenCV's ``pointPolygonTest``, pixel convention: (0, 0) is the centre of the
top-left pixel). A path *crosses* a zone when one of its vertices is in it or one of its
segments cuts an edge of the polygon, so a path is refused even if it only grazes a zone
between two sampled points.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["MAX_ZONE_VERTICES", "NoFireZone", "ZoneSet", "check_polygon"]

MAX_ZONE_VERTICES = 256


def _segments_intersect(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray
                        ) -> np.ndarray:
    """Whether segments p0-p1 (M, 2) and q0-q1 (N, 2) intersect (touching counts): (M, N)."""
    def orient(a, b, c):
        return ((b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1])
                - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0]))

    def on_segment(a, b, c):  # c collinear with a-b: is it within the box of a-b?
        return ((np.minimum(a[..., 0], b[..., 0]) <= c[..., 0])
                & (c[..., 0] <= np.maximum(a[..., 0], b[..., 0]))
                & (np.minimum(a[..., 1], b[..., 1]) <= c[..., 1])
                & (c[..., 1] <= np.maximum(a[..., 1], b[..., 1])))

    a, b = p0[:, None, :], p1[:, None, :]
    c, d = q0[None, :, :], q1[None, :, :]
    d1, d2 = orient(c, d, a), orient(c, d, b)
    d3, d4 = orient(a, b, c), orient(a, b, d)
    proper = (((d1 > 0) & (d2 < 0)) | ((d1 < 0) & (d2 > 0))) & (
        ((d3 > 0) & (d4 < 0)) | ((d3 < 0) & (d4 > 0)))
    touch = ((d1 == 0) & on_segment(c, d, a)) | ((d2 == 0) & on_segment(c, d, b)) | (
        (d3 == 0) & on_segment(a, b, c)) | ((d4 == 0) & on_segment(a, b, d))
    return proper | touch


def check_polygon(points_px: Iterable[Iterable[float]], *, name: str = "points"
                  ) -> np.ndarray:
    """Validate a zone polygon: 3..MAX_ZONE_VERTICES finite (u, v) vertices, non-zero area,
    edges that do not cross each other. Returns it as (N, 2) floats; raises ValueError
    naming ``name``."""
    try:
        p = np.asarray(list(points_px), float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a list of [u, v] pairs") from exc
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{name} must be a list of [u, v] pairs")
    if not 3 <= len(p) <= MAX_ZONE_VERTICES:
        raise ValueError(f"{name}: a zone needs 3 to {MAX_ZONE_VERTICES} vertices, "
                         f"got {len(p)}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite numbers")
    same = np.flatnonzero(np.all(np.abs(p - np.roll(p, -1, axis=0)) < 1e-9, axis=1))
    if len(same):
        i = int(same[0])
        raise ValueError(f"{name}: vertices {i} and {(i + 1) % len(p)} are the same point")
    if abs(cv2.contourArea(p.astype(np.float32))) < 1.0:
        raise ValueError(f"{name}: the polygon has (almost) no area (< 1 px^2)")
    n = len(p)
    a, b = p, np.roll(p, -1, axis=0)
    hits = _segments_intersect(a, b, a, b)
    for i, j in itertools.combinations(range(n), 2):
        adjacent = j == i + 1 or (i == 0 and j == n - 1)
        if hits[i, j] and not adjacent:
            raise ValueError(f"{name}: the polygon's edges {i} and {j} cross each other")
    return p


@dataclass(frozen=True)
class NoFireZone:
    """A polygon (N, 2) in pixels of ``camera``."""

    id: int
    camera: str
    polygon_px: np.ndarray

    def contains(self, uv_px: Iterable[float]) -> bool:
        """Inside or on the boundary (OpenCV works in float32: "on" holds to ~3e-5 px)."""
        u, v = (float(x) for x in uv_px)
        return cv2.pointPolygonTest(self.polygon_px.astype(np.float32).reshape(-1, 1, 2),
                                    (u, v), False) >= 0

    def first_crossing(self, polyline_px: np.ndarray) -> int | None:
        """Index of the first vertex in the zone, or of the first segment that cuts the zone's
        boundary (its start vertex), along the polyline (M, 2); None if it stays out."""
        pts = np.asarray(polyline_px, float).reshape(-1, 2)
        first = None
        for i, p in enumerate(pts):
            if self.contains(p):
                first = i
                break
        if len(pts) >= 2:
            poly = self.polygon_px
            hit = _segments_intersect(pts[:-1], pts[1:], poly, np.roll(poly, -1, axis=0))
            rows = np.flatnonzero(hit.any(axis=1))
            if len(rows) and (first is None or rows[0] < first):
                first = int(rows[0])
        return first

    def to_json(self) -> dict:
        return {"id": self.id, "camera": self.camera,
                "points": [[float(u), float(v)] for u, v in self.polygon_px]}


class ZoneSet:
    """The no-fire zones of a session, with stable integer ids. Readers in other threads
    see a consistent snapshot (the loop thread is the only writer)."""

    def __init__(self) -> None:
        self._zones: dict[int, NoFireZone] = {}
        self._next_id = 1

    def __len__(self) -> int:
        return len(self._zones)

    def _snapshot(self) -> list[NoFireZone]:
        return list(self._zones.values())  # one C call: atomic under the GIL

    def __iter__(self):
        return iter(self._snapshot())

    def add(self, camera: str, points_px: Iterable[Iterable[float]]) -> NoFireZone:
        zone = NoFireZone(self._next_id, camera, check_polygon(points_px))
        self._zones[zone.id] = zone
        self._next_id += 1
        return zone

    def move(self, zone_id: int, points_px: np.ndarray) -> NoFireZone:
        """The zone ``zone_id`` with its polygon where the tissue has carried it (same id,
        same vertex count; :mod:`servo.tissue_tracking`). KeyError for an unknown id."""
        z = self._zones[zone_id]
        p = np.asarray(points_px, float).reshape(-1, 2)
        if p.shape != z.polygon_px.shape or not np.all(np.isfinite(p)):
            raise ValueError(f"zone {zone_id}: a moved polygon must have its "
                             f"{len(z.polygon_px)} finite vertices")
        moved = NoFireZone(z.id, z.camera, p)
        self._zones[zone_id] = moved
        return moved

    def remove(self, zone_id: int) -> NoFireZone:
        """Raises KeyError for an unknown id."""
        if zone_id not in self._zones:
            raise KeyError(zone_id)
        return self._zones.pop(zone_id)

    def clear(self) -> None:
        self._zones.clear()

    def cameras(self) -> set[str]:
        return {z.camera for z in self._snapshot()}

    def containing(self, pixels: Mapping[str, Iterable[float] | None]) -> NoFireZone | None:
        """The first zone containing the pixel given for its camera (None pixels skipped)."""
        for z in self._snapshot():
            p = pixels.get(z.camera)
            if p is not None and z.contains(p):
                return z
        return None

    def crossing(self, paths: Mapping[str, np.ndarray]) -> tuple[NoFireZone, int] | None:
        """The first zone crossed by the path of its camera, with the path index."""
        for z in self._snapshot():
            if z.camera in paths:
                i = z.first_crossing(paths[z.camera])
                if i is not None:
                    return z, i
        return None

    def to_json(self) -> list[dict]:
        return [z.to_json() for z in self._snapshot()]
