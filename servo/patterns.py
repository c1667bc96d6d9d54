"""Scan patterns as clinical laser scanners offer them (line, arc, circle, spiral, raster
fill of a polygon), as image polylines to run as paths (:class:`servo.goals.PathGoal`).

Every pattern is a pure function returning an (N, 2) polyline in pixels, built from a centre
``[u, v]``, a size, an orientation ``angle_deg`` (image axes: u right, v down, so a positive
angle turns clockwise on screen), a ``spacing_px`` (between the turns of a spiral, the rows
of a raster, the vertices of smooth curves) and a number of ``passes`` (the pattern is run
``passes`` times, back and forth for open patterns so that the spot never jumps).

- ``line``: ``size_px`` long, centred, along ``angle_deg``.
- ``arc``: an arc of a circle of diameter ``size_px`` spanning ``sweep_deg`` (default 180),
  centred on ``angle_deg``.
- ``circle``: diameter ``size_px``, starting at ``angle_deg``, closed.
- ``spiral``: an Archimedean spiral from the centre out to diameter ``size_px``, turns
  ``spacing_px`` apart (``r = spacing * phi / 2 pi``).
- ``raster``: zig-zag fill of a polygon (image vertices), rows ``spacing_px`` apart along
  ``angle_deg``, each row clipped to the polygon (even-odd rule; a row crossing a concave
  polygon's notch keeps its first and last crossing so the zig-zag stays one stroke).

:class:`PatternSpec` validates a request and builds it; :meth:`PatternSpec.polyline` is what
the console runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["KINDS", "PatternSpec", "arc", "circle", "line", "raster", "spiral"]

KINDS = ("line", "arc", "circle", "spiral", "raster")
MAX_SIZE_PX = 2000.0
VERTEX_STEP_PX = 2.0  # vertex spacing of curved patterns


def _rot(angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def _passes(p: np.ndarray, passes: int, closed: bool) -> np.ndarray:
    """Repeat a pattern: closed ones loop, open ones go back and forth."""
    out = [p]
    for k in range(1, passes):
        nxt = p if closed else (p[::-1] if k % 2 else p)
        out.append(nxt[1:])
    return np.vstack(out)


def line(center, size_px: float, angle_deg: float = 0.0, passes: int = 1) -> np.ndarray:
    c = np.asarray(center, float)
    d = _rot(angle_deg) @ [0.5 * size_px, 0.0]
    return _passes(np.array([c - d, c + d]), passes, closed=False)


def arc(center, size_px: float, angle_deg: float = 0.0, passes: int = 1, *,
        sweep_deg: float = 180.0, step_px: float = VERTEX_STEP_PX) -> np.ndarray:
    r = 0.5 * size_px
    sweep = math.radians(sweep_deg)
    n = max(2, int(math.ceil(r * sweep / step_px)) + 1)
    phi = math.radians(angle_deg) + np.linspace(-0.5 * sweep, 0.5 * sweep, n)
    p = np.asarray(center, float) + r * np.column_stack([np.cos(phi), np.sin(phi)])
    return _passes(p, passes, closed=False)


def circle(center, size_px: float, angle_deg: float = 0.0, passes: int = 1, *,
           step_px: float = VERTEX_STEP_PX) -> np.ndarray:
    r = 0.5 * size_px
    n = max(8, int(math.ceil(2 * math.pi * r / step_px)))
    phi = math.radians(angle_deg) + np.linspace(0.0, 2 * math.pi, n + 1)
    p = np.asarray(center, float) + r * np.column_stack([np.cos(phi), np.sin(phi)])
    p[-1] = p[0]
    return _passes(p, passes, closed=True)


def spiral(center, size_px: float, angle_deg: float = 0.0, spacing_px: float = 10.0,
           passes: int = 1, *, step_px: float = VERTEX_STEP_PX) -> np.ndarray:
    r_max = 0.5 * size_px
    b = spacing_px / (2 * math.pi)
    phi_max = r_max / b
    # vertices ~step_px apart along the arc (ds = sqrt(r^2 + b^2) dphi)
    phis = [0.0]
    while phis[-1] < phi_max:
        r = b * phis[-1]
        phis.append(min(phis[-1] + step_px / math.hypot(r, b), phi_max))
    phi = np.array(phis)
    a = phi + math.radians(angle_deg)
    p = np.asarray(center, float) + (b * phi)[:, None] * np.column_stack([np.cos(a), np.sin(a)])
    return _passes(p, passes, closed=False)


def _row_crossings(poly: np.ndarray, y: float) -> list[float]:
    xs = []
    for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        if (y0 <= y < y1) or (y1 <= y < y0):
            xs.append(x0 + (y - y0) * (x1 - x0) / (y1 - y0))
    return sorted(xs)


def raster(polygon_px, angle_deg: float = 0.0, spacing_px: float = 10.0,
           passes: int = 1) -> np.ndarray:
    """Zig-zag rows ``spacing_px`` apart, along ``angle_deg``, clipped to the polygon: one row
    per ``spacing_px`` of the polygon's extent across the rows, centred in it."""
    poly = np.asarray(polygon_px, float)
    c = poly.mean(axis=0)
    R = _rot(angle_deg)
    local = (poly - c) @ R  # rows along local x
    y0, y1 = local[:, 1].min(), local[:, 1].max()
    n = max(1, int(math.floor((y1 - y0) / spacing_px)))
    ys = y0 + 0.5 * ((y1 - y0) - (n - 1) * spacing_px) + spacing_px * np.arange(n)
    pts = []
    for y in ys:
        xs = _row_crossings(local, float(y))
        if len(xs) < 2:
            continue
        a, b = xs[0], xs[-1]
        row = [(a, y), (b, y)] if len(pts) // 2 % 2 == 0 else [(b, y), (a, y)]
        pts.extend(row)
    if len(pts) < 2:
        raise ValueError("spacing_px is too large for the polygon: no raster row fits")
    p = np.array(pts) @ R.T + c
    return _passes(p, passes, closed=False)


@dataclass(frozen=True)
class PatternSpec:
    """A scan pattern request, validated (ValueError naming the field).

    ``size_px``: length (line), diameter (arc, circle, spiral); a raster takes its size from
    ``polygon`` (image vertices, >= 3; ``center`` is then unused). ``speed_px_s``: the spot
    speed along the pattern, at most ``max_speed_px_s`` (what the mirror can follow, from
    :class:`servo.timing.MirrorLimits`).
    """

    kind: str
    center: tuple[float, float]
    size_px: float = 0.0
    angle_deg: float = 0.0
    spacing_px: float = 10.0
    passes: int = 1
    speed_px_s: float = 100.0
    polygon: tuple[tuple[float, float], ...] | None = None
    sweep_deg: float = 180.0
    max_speed_px_s: float = field(default=1800.0, repr=False)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        c = np.asarray(self.center, float)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError("center must be two finite pixel coordinates [u, v]")
        for name in ("angle_deg", "sweep_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        if not (isinstance(self.passes, int) and not isinstance(self.passes, bool)
                and 1 <= self.passes <= 100):
            raise ValueError(f"passes must be an integer from 1 to 100, got {self.passes!r}")
        if not (math.isfinite(self.speed_px_s) and self.speed_px_s > 0):
            raise ValueError(f"speed_px_s must be positive, got {self.speed_px_s!r}")
        if self.speed_px_s > self.max_speed_px_s:
            raise ValueError(f"speed_px_s {self.speed_px_s:g} is above what the mirror can "
                             f"follow ({self.max_speed_px_s:.0f} px/s)")
        if not (math.isfinite(self.spacing_px) and self.spacing_px > 0):
            raise ValueError(f"spacing_px must be positive, got {self.spacing_px!r}")
        if self.kind == "raster":
            if self.polygon is None:
                raise ValueError("polygon is required for a raster")
            poly = np.asarray(self.polygon, float)
            if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.all(
                    np.isfinite(poly)):
                raise ValueError("polygon must be at least 3 finite [u, v] vertices")
            extent = float(np.max(poly.max(axis=0) - poly.min(axis=0)))
            if extent > MAX_SIZE_PX:
                raise ValueError(f"polygon is too large ({extent:.0f} px > {MAX_SIZE_PX:.0f})")
            if self.spacing_px > extent:
                raise ValueError("spacing_px is larger than the polygon")
            return
        if not (math.isfinite(self.size_px) and 0 < self.size_px <= MAX_SIZE_PX):
            raise ValueError(f"size_px must be in (0, {MAX_SIZE_PX:.0f}] px, got "
                             f"{self.size_px!r}")
        if self.kind == "spiral" and self.spacing_px > 0.5 * self.size_px:
            raise ValueError("spacing_px is larger than the spiral's radius")
        if self.kind != "spiral" and self.spacing_px > self.size_px:
            raise ValueError("spacing_px is larger than size_px")
        if self.kind == "arc" and not 0 < self.sweep_deg <= 360:
            raise ValueError("sweep_deg must be in (0, 360]")

    def polyline(self) -> np.ndarray:
        """The pattern's (N, 2) image polyline."""
        k = self.kind
        if k == "line":
            return line(self.center, self.size_px, self.angle_deg, self.passes)
        if k == "arc":
            return arc(self.center, self.size_px, self.angle_deg, self.passes,
                       sweep_deg=self.sweep_deg, step_px=min(VERTEX_STEP_PX, self.spacing_px))
        if k == "circle":
            return circle(self.center, self.size_px, self.angle_deg, self.passes,
                          step_px=min(VERTEX_STEP_PX, self.spacing_px))
        if k == "spiral":
            return spiral(self.center, self.size_px, self.angle_deg, self.spacing_px,
                          self.passes)
        return raster(self.polygon, self.angle_deg, self.spacing_px, self.passes)
