"""Scan patterns: geometry against independent computations (OpenCV, matplotlib, formulas)
and the validation of requests."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from servo.patterns import PatternSpec, arc, circle, line, raster, spiral

C = np.array([320.0, 240.0])


def _length(p):
    return float(cv2.arcLength(p.astype(np.float32).reshape(-1, 1, 2), False))


def test_line_length_centre_angle_and_passes():
    p = line(C, 80.0, 30.0)
    assert _length(p) == pytest.approx(80.0, rel=1e-6)
    assert p.mean(axis=0) == pytest.approx(C)
    d = p[1] - p[0]
    assert math.degrees(math.atan2(d[1], d[0])) == pytest.approx(30.0)
    p3 = line(C, 80.0, 30.0, passes=3)
    assert _length(p3) == pytest.approx(240.0, rel=1e-6)
    assert p3[-1] == pytest.approx(p[-1]) and p3[1] == pytest.approx(p[1])  # back and forth


def test_circle_diameter_closure_and_passes():
    p = circle(C, 100.0, 10.0)
    r = np.linalg.norm(p - C, axis=1)
    assert r == pytest.approx(np.full(len(p), 50.0))
    assert p[0] == pytest.approx(p[-1])
    # perimeter of the inscribed polygon vs pi d, and its area vs pi r^2 (OpenCV)
    assert _length(p) == pytest.approx(math.pi * 100.0, rel=1e-3)
    assert cv2.contourArea(p.astype(np.float32)) == pytest.approx(math.pi * 2500, rel=2e-3)
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert steps.max() <= 2.0 + 1e-9
    assert _length(circle(C, 100.0, passes=2)) == pytest.approx(2 * _length(p), rel=1e-6)


def test_arc_sweep_and_radius():
    p = arc(C, 60.0, 90.0, sweep_deg=120.0)
    assert np.linalg.norm(p - C, axis=1) == pytest.approx(np.full(len(p), 30.0))
    ends = [math.degrees(math.atan2(*(q - C)[::-1])) for q in (p[0], p[-1])]
    assert ends == pytest.approx([30.0, 150.0])
    assert _length(p) == pytest.approx(30.0 * math.radians(120.0), rel=1e-3)


def test_spiral_turn_spacing_and_size():
    p = spiral(C, 120.0, 0.0, spacing_px=8.0)
    r = np.linalg.norm(p - C, axis=1)
    assert r[0] == pytest.approx(0.0) and r[-1] == pytest.approx(60.0)
    # independent: along a ray, successive turns cross 8 px apart
    phi = np.unwrap(np.arctan2(p[1:, 1] - C[1], p[1:, 0] - C[0]))
    slope = np.polyfit(phi, r[1:], 1)[0]
    assert 2 * math.pi * slope == pytest.approx(8.0, rel=1e-3)
    hits = []
    for a, b in zip(p[:-1], p[1:], strict=True):  # crossings of the ray v = C_v, u > C_u
        if (a[1] - C[1]) * (b[1] - C[1]) < 0:
            u = a[0] + (C[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            if u > C[0]:
                hits.append(u - C[0])
    assert np.diff(sorted(hits)) == pytest.approx(np.full(len(hits) - 1, 8.0), abs=0.1)


@pytest.mark.parametrize("angle", [0.0, 25.0, 90.0])
def test_raster_rows_spacing_and_clipping(angle):
    poly = np.array([[200, 150], [420, 170], [440, 330], [230, 300]], float)
    p = raster(poly, angle, spacing_px=12.0)
    rows = p.reshape(-1, 2, 2)
    n = np.array([-math.sin(math.radians(angle)), math.cos(math.radians(angle))])
    off = rows[:, 0] @ n
    assert rows[:, 1] @ n == pytest.approx(off)  # each row along angle
    assert np.diff(off) == pytest.approx(np.full(len(off) - 1, 12.0))
    # every end on the polygon's boundary, every row's middle inside (OpenCV, matplotlib)
    contour = poly.astype(np.float32).reshape(-1, 1, 2)
    for q in p:
        assert abs(cv2.pointPolygonTest(contour, (float(q[0]), float(q[1])), True)) < 1e-3
    assert MplPath(poly).contains_points(rows.mean(axis=1)).all()
    # rows x spacing covers the polygon's area (a row per spacing-wide strip)
    lengths = np.linalg.norm(rows[:, 1] - rows[:, 0], axis=1)
    assert lengths.sum() * 12.0 == pytest.approx(cv2.contourArea(contour), rel=0.05)
    # zig-zag: the rows alternate direction, one stroke
    along = np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle))])
    sense = np.sign((rows[:, 1] - rows[:, 0]) @ along)
    assert np.all(sense[1:] == -sense[:-1])


def test_spec_builds_every_kind():
    for kind in ("line", "arc", "circle", "spiral"):
        p = PatternSpec(kind, (320.0, 240.0), size_px=60.0, spacing_px=5.0).polyline()
        assert p.ndim == 2 and p.shape[1] == 2 and np.all(np.isfinite(p))
    sq = ((300, 200), (360, 200), (360, 260), (300, 260))
    p = PatternSpec("raster", (0, 0), polygon=sq, spacing_px=10.0, passes=2).polyline()
    assert len(p) == 2 * 12 - 1  # 6 rows of 2 vertices, run twice (shared turn point)


@pytest.mark.parametrize("kwargs, field", [
    ({"kind": "hexagon"}, "kind"),
    ({"size_px": -5.0}, "size_px"),
    ({"size_px": 1e6}, "size_px"),
    ({"size_px": 20.0, "spacing_px": 30.0}, "spacing_px"),
    ({"passes": 0}, "passes"),
    ({"passes": 2.5}, "passes"),
    ({"speed_px_s": 1e5}, "speed_px_s"),
    ({"speed_px_s": -1.0}, "speed_px_s"),
    ({"center": (np.nan, 1.0)}, "center"),
    ({"kind": "raster"}, "polygon"),
    ({"kind": "spiral", "size_px": 20.0, "spacing_px": 15.0}, "spacing_px"),
])
def test_spec_refuses_bad_parameters_naming_the_field(kwargs, field):
    args = {"kind": "circle", "center": (320.0, 240.0), "size_px": 50.0, **kwargs}
    with pytest.raises(ValueError, match=field):
        PatternSpec(**args)
