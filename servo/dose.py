"""Dose on the tissue: the fluence (J/cm^2) deposited by the treatment laser, accumulated on a
grid of the tissue, and an optional limit the interlock can query.

The spot
--------
:class:`SpotModel`: treatment power ``power_w`` (W) and spot diameter ``diameter_mm``:

- ``"top_hat"``: uniform irradiance ``P / (pi (d/2)^2)`` inside the diameter, none outside;
- ``"gaussian"``: ``d`` is the 1/e^2 diameter (``w = d / 2``), irradiance
  ``2 P / (pi w^2) exp(-2 r^2 / w^2)`` (peak twice the top-hat's; 86.5 % of the power inside
  the diameter); it is deposited out to ``2 w`` (99.97 % of the power).

The grid
--------
:class:`FluenceMap`: square cells of ``cell_mm`` on the tissue, in 2-D tissue coordinates
(mm; for the flat simulated tissue, coordinates in its plane, :class:`TissueFrame`). Each
loop period the console calls :meth:`FluenceMap.deposit` with the spot position and the
period while the treatment laser emits; the energy of a moving spot is spread along the
segment from its previous position (sub-steps no longer than a quarter of the diameter or
of a cell), so a scanned line deposits a continuous stripe.

Analytic checks (tests): a top-hat spot held still for ``t`` s gives ``P t / area`` inside
it; a line scanned at speed ``v`` deposits ``P / v`` (J/mm) per unit length, i.e. a mean of
``P / (v d)`` across its width ``d`` (top-hat, away from the ends; on its centre line
``4 P / (pi v d)``).

The limit
---------
``max_fluence_j_cm2`` (None: no limit): :meth:`FluenceMap.would_exceed` tells whether one
more period of emission at a position would push any cell past it, so the interlock stops
emission where the limit is reached (and only there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["DoseTracker", "FluenceMap", "SpotModel", "TissueFrame", "fluence_overlay_rgba",
           "load_fluence", "save_fluence"]

MM2_PER_CM2 = 100.0


@dataclass(frozen=True)
class SpotModel:
    power_w: float
    diameter_mm: float
    profile: str = "top_hat"  # "top_hat" | "gaussian"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.power_w) and self.power_w >= 0):
            raise ValueError(f"power_w must be a finite power >= 0 W, got {self.power_w!r}")
        if not (math.isfinite(self.diameter_mm) and 0 < self.diameter_mm <= 50):
            raise ValueError(f"diameter_mm must be in (0, 50] mm, got {self.diameter_mm!r}")
        if self.profile not in ("top_hat", "gaussian"):
            raise ValueError(f"profile must be 'top_hat' or 'gaussian', got {self.profile!r}")

    @property
    def reach_mm(self) -> float:
        """Radius beyond which nothing is deposited."""
        return 0.5 * self.diameter_mm * (2.0 if self.profile == "gaussian" else 1.0)

    def irradiance_w_mm2(self, r_mm: np.ndarray) -> np.ndarray:
        r = np.asarray(r_mm, float)
        R = 0.5 * self.diameter_mm
        if self.profile == "top_hat":
            return np.where(r <= R, self.power_w / (math.pi * R * R), 0.0)
        return np.where(r <= 2 * R, 2 * self.power_w / (math.pi * R * R)
                        * np.exp(-2.0 * (r / R) ** 2), 0.0)


@dataclass(frozen=True)
class TissueFrame:
    """2-D tissue coordinates (mm) of 3-D points: ``((X - origin) . e1, (X - origin) . e2)``."""

    origin_mm: tuple[float, float, float]
    e1: tuple[float, float, float]
    e2: tuple[float, float, float]

    def to_2d(self, X_mm: np.ndarray) -> np.ndarray:
        d = np.asarray(X_mm, float) - np.asarray(self.origin_mm, float)
        return np.stack([d @ np.asarray(self.e1, float), d @ np.asarray(self.e2, float)],
                        axis=-1)


class FluenceMap:
    """Fluence accumulated on a tissue grid.

    Parameters
    ----------
    spot : the treatment spot.
    origin_mm : (2,) tissue coordinates of the grid's corner (cell (0, 0)'s lower corner).
    size_mm : (2,) extent of the grid.
    cell_mm : cell side (default 0.05 mm).
    max_fluence_j_cm2 : the limit per area, or None.
    """

    def __init__(self, spot: SpotModel, origin_mm=(-10.0, -10.0), size_mm=(20.0, 20.0), *,
                 cell_mm: float = 0.05, max_fluence_j_cm2: float | None = None) -> None:
        if not (math.isfinite(cell_mm) and 0 < cell_mm <= 1):
            raise ValueError(f"cell_mm must be in (0, 1] mm, got {cell_mm!r}")
        size = np.asarray(size_mm, float)
        if size.shape != (2,) or not np.all(size > 0) or not np.all(np.isfinite(size)):
            raise ValueError("size_mm must be two positive extents")
        if max_fluence_j_cm2 is not None and not (math.isfinite(max_fluence_j_cm2)
                                                  and max_fluence_j_cm2 > 0):
            raise ValueError(f"max_fluence_j_cm2 must be positive, got {max_fluence_j_cm2!r}")
        self.spot = spot
        self.origin = np.asarray(origin_mm, float)
        self.cell_mm = float(cell_mm)
        nx, ny = (int(math.ceil(s / cell_mm)) for s in size)
        self.fluence_j_cm2 = np.zeros((ny, nx))  # rows: y, columns: x
        self.max_fluence_j_cm2 = max_fluence_j_cm2
        self.energy_j = 0.0
        self._last: np.ndarray | None = None

    def centres_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell centre coordinates: x (nx,), y (ny,)."""
        ny, nx = self.fluence_j_cm2.shape
        return (self.origin[0] + (np.arange(nx) + 0.5) * self.cell_mm,
                self.origin[1] + (np.arange(ny) + 0.5) * self.cell_mm)

    def _window(self, p: np.ndarray):
        r = self.spot.reach_mm + self.cell_mm
        ny, nx = self.fluence_j_cm2.shape
        i0 = max(int((p[0] - r - self.origin[0]) / self.cell_mm), 0)
        i1 = min(int((p[0] + r - self.origin[0]) / self.cell_mm) + 1, nx)
        j0 = max(int((p[1] - r - self.origin[1]) / self.cell_mm), 0)
        j1 = min(int((p[1] + r - self.origin[1]) / self.cell_mm) + 1, ny)
        if i0 >= i1 or j0 >= j1:
            return None
        x = self.origin[0] + (np.arange(i0, i1) + 0.5) * self.cell_mm
        y = self.origin[1] + (np.arange(j0, j1) + 0.5) * self.cell_mm
        rr = np.hypot(x[None, :] - p[0], y[:, None] - p[1])
        return (slice(j0, j1), slice(i0, i1)), rr

    def _increment(self, p: np.ndarray, dt_s: float):
        w = self._window(p)
        if w is None:
            return None
        sl, rr = w
        return sl, self.spot.irradiance_w_mm2(rr) * dt_s * MM2_PER_CM2

    def _samples(self, p: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
        if previous is None:
            return p[None]
        step = 0.25 * min(self.spot.diameter_mm, max(self.cell_mm, 1e-3))
        n = max(1, int(math.ceil(np.hypot(*(p - previous)) / step)))
        f = (np.arange(n) + 0.5) / n  # midpoints of n equal sub-steps
        return previous + f[:, None] * (p - previous)

    def deposit(self, position_mm, dt_s: float, *, from_mm=None) -> None:
        """Add one period of emission: ``dt_s`` at ``position_mm`` (2,), spread along the
        segment from ``from_mm`` when given (the previous period's position)."""
        p = np.asarray(position_mm, float)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError("position_mm must be two finite tissue coordinates")
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"dt_s must be >= 0, got {dt_s!r}")
        prev = None if from_mm is None else np.asarray(from_mm, float)
        pts = self._samples(p, prev)
        for q in pts:
            inc = self._increment(q, dt_s / len(pts))
            if inc is not None:
                self.fluence_j_cm2[inc[0]] += inc[1]
        self.energy_j += self.spot.power_w * dt_s
        self._last = p

    def would_exceed(self, position_mm, dt_s: float = 0.002) -> bool:
        """True when ``dt_s`` more of emission at ``position_mm`` would push a cell past the
        limit (always False without a limit)."""
        if self.max_fluence_j_cm2 is None:
            return False
        inc = self._increment(np.asarray(position_mm, float), dt_s)
        if inc is None:
            return False
        sl, add = inc
        return bool(np.any((self.fluence_j_cm2[sl] + add > self.max_fluence_j_cm2) & (add > 0)))

    def peak_j_cm2(self) -> float:
        return float(self.fluence_j_cm2.max())

    def cell(self, position_mm) -> tuple[int, int] | None:
        """(row, column) of the cell containing ``position_mm``, None outside the grid."""
        p = np.asarray(position_mm, float)
        i = math.floor((p[0] - self.origin[0]) / self.cell_mm)
        j = math.floor((p[1] - self.origin[1]) / self.cell_mm)
        ny, nx = self.fluence_j_cm2.shape
        return (j, i) if 0 <= i < nx and 0 <= j < ny else None

    def at(self, position_mm) -> float:
        """Fluence (J/cm^2) of the cell containing ``position_mm`` (ValueError outside the
        grid: a negative index would silently wrap to the far side)."""
        c = self.cell(position_mm)
        if c is None:
            raise ValueError(f"position_mm {list(position_mm)} is outside the dose map")
        return float(self.fluence_j_cm2[c])

    def to_json(self, *, stride: int = 1) -> dict:
        """The grid (downsampled by ``stride``) for the API and the report."""
        F = self.fluence_j_cm2[::stride, ::stride]
        return {"origin_mm": self.origin.tolist(), "cell_mm": self.cell_mm * stride,
                "shape": list(F.shape), "fluence_j_cm2": F.round(6).tolist(),
                "peak_j_cm2": self.peak_j_cm2(), "energy_j": self.energy_j,
                "max_fluence_j_cm2": self.max_fluence_j_cm2,
                "spot": {"power_w": self.spot.power_w, "diameter_mm": self.spot.diameter_mm,
                         "profile": self.spot.profile}}


class DoseTracker:
    """The fluence on the tissue during a session, fed by the servo loop every period.

    The spot's tissue position comes from the calibrated stereo pair
    (:class:`servo.stereo.MetricStereo`): triangulated from both spots in stereo mode, or
    the left camera's ray met with the calibration's tissue plane in mono mode (exact only
    where the tissue is that plane). Tissue coordinates are the projection on that plane
    (:meth:`servo.stereo.TissuePlane.to_2d`), so the map is centred on the workspace.

    On moving tissue the map is fixed to the tissue by an anchor
    (:attr:`anchor`, a :class:`servo.tissue_tracking.Anchor` the loop places where the
    laser is first armed): the spot's pixels are carried back through the anchor's map to
    the frame it was drawn on before they are placed, so a tissue point keeps its cell
    however the tissue has moved since, and the limit counts what that point received.
    While the anchor is lost the spot is not placed (with a limit set, no emission).

    Parameters
    ----------
    stereo : the metric stereo pair.
    spot : power and diameter of the treatment spot.
    max_fluence_j_cm2 : the interlock's limit per area (None: no limit).
    size_mm, cell_mm : extent (centred on the tissue plane's origin) and cell of the grid.
    """

    def __init__(self, stereo, spot: SpotModel, *, max_fluence_j_cm2: float | None = None,
                 size_mm: float = 20.0, cell_mm: float = 0.05) -> None:
        self.stereo = stereo
        self.map = FluenceMap(spot, (-0.5 * size_mm, -0.5 * size_mm), (size_mm, size_mm),
                              cell_mm=cell_mm, max_fluence_j_cm2=max_fluence_j_cm2)
        self.emitting_s = 0.0
        self.last_mm: np.ndarray | None = None  # tissue position of the last period seen
        self.last_seen_mm: np.ndarray | None = None  # the last known one (for the display)
        self.last_interval_s: float | None = None  # between the last two steps
        self.blocked = False  # the last period was refused by the limit
        self._t_prev: float | None = None
        # The tissue the map is fixed to when it moves (None: still tissue, or not yet).
        self.anchor = None

    @property
    def spot(self) -> SpotModel:
        return self.map.spot

    def set_spot(self, spot: SpotModel) -> None:
        """New power or diameter: what was deposited stays, later periods use ``spot``."""
        self.map.spot = spot

    def set_limit(self, max_fluence_j_cm2: float | None) -> None:
        if max_fluence_j_cm2 is not None and not (math.isfinite(max_fluence_j_cm2)
                                                  and max_fluence_j_cm2 > 0):
            raise ValueError(f"max_fluence_j_cm2 must be positive, got {max_fluence_j_cm2!r}")
        self.map.max_fluence_j_cm2 = max_fluence_j_cm2

    def clear(self) -> None:
        """Zero the map (a new treatment area; on moving tissue the next arming fixes it to
        the tissue again)."""
        self.map.fluence_j_cm2[:] = 0.0
        self.map.energy_j = 0.0
        self.emitting_s = 0.0
        self.anchor = None
        self.last_mm = self.last_seen_mm = None

    def position_mm(self, uv: dict, *, stereo: bool) -> np.ndarray | None:
        """Tissue coordinates (2,) of the spot seen at ``uv`` (camera -> (2,) px or None),
        or None when it cannot be placed (nor while the :attr:`anchor` is not ok).
        With an anchor, the pixels are first carried back to the frame it was drawn on."""
        a = self.anchor
        if a is not None:
            if not a.ok:
                return None
            uv = {c: a.unmap(c, np.asarray(p, float)) for c, p in uv.items()
                  if p is not None and c in a.cameras}
        left, right = uv.get("left"), uv.get("right")
        if left is None:
            return None
        if stereo and right is not None:
            X = self.stereo.triangulate_mm(left, right)
        else:
            X = self.stereo.on_tissue_mm(left)
        if X is None or not np.all(np.isfinite(X)):
            return None
        return self.stereo.tissue.to_2d(X)

    def step(self, position_mm: np.ndarray | None, clock_s: float, *, emitted: bool) -> None:
        """One loop period, before the laser is gated: the spot is at ``position_mm`` (None:
        unknown) at ``clock_s``; ``emitted``: the laser was on since the previous step.

        The laser keeps the state the previous step gave it until this step, so that
        interval (measured, not the nominal period: a late step kept the laser on longer)
        is deposited along the segment from the previous position to this one."""
        prev, t_prev = self.last_mm, self._t_prev
        if emitted and t_prev is not None and clock_s > t_prev:
            dt = clock_s - t_prev
            end = position_mm if position_mm is not None else prev
            if end is not None:
                start = prev if prev is not None else end
                self.map.deposit(end, dt, from_mm=start)
            else:  # the spot could not be placed: the energy is counted, not mapped
                self.map.energy_j += self.map.spot.power_w * dt
            self.emitting_s += dt
        self.last_interval_s = None if t_prev is None else clock_s - t_prev
        self.last_mm, self._t_prev = position_mm, clock_s
        if position_mm is not None:
            self.last_seen_mm = position_mm

    def blocks(self, dt_s: float) -> bool:
        """True when ``dt_s`` more of emission at the last observed position would pass the
        limit (or the position is unknown while a limit is set: the dose could not be
        mapped). The loop passes the longer of its period and its last interval."""
        if self.map.max_fluence_j_cm2 is None:
            self.blocked = False
        else:
            self.blocked = self.last_mm is None or self.map.would_exceed(self.last_mm, dt_s)
        return self.blocked

    def summary(self) -> dict:
        """Totals for the state and the report (J, J/cm^2, s)."""
        m = self.map
        c = None if self.last_seen_mm is None else m.cell(self.last_seen_mm)
        at = None if c is None else round(float(m.fluence_j_cm2[c]), 6)
        limit = m.max_fluence_j_cm2
        unplaced = bool(limit is not None and self.blocked and self.last_mm is None)
        a = self.anchor
        return {
            "energy_j": round(m.energy_j, 6), "peak_j_cm2": round(m.peak_j_cm2(), 6),
            "emitting_s": round(self.emitting_s, 4), "at_spot_j_cm2": at,
            "spot_mm": None if self.last_seen_mm is None else [round(float(x), 4)
                                                          for x in self.last_seen_mm],
            "power_w": m.spot.power_w, "spot_diameter_mm": m.spot.diameter_mm,
            "profile": m.spot.profile, "max_fluence_j_cm2": limit,
            "limit_reached": bool(limit is not None and self.blocked and not unplaced),
            # A limit is set and the spot cannot be placed on the map (not seen, or the
            # tissue the map is fixed to is lost): no emission until it can.
            "unplaced": unplaced,
            "fixed_to_tissue": None if a is None else {"ok": a.ok, "reason": a.reason},
        }


def fluence_overlay_rgba(tracker: DoseTracker, camera: str, size_px: tuple[int, int], *,
                         full_scale_j_cm2: float | None = None) -> np.ndarray:
    """The fluence map drawn over ``camera``'s image: (H, W, 4) uint8 RGBA.

    Each tissue cell is mapped into the image through the tissue plane's homography
    (:meth:`servo.stereo.MetricStereo.tissue2image`, ``cv2.warpPerspective``), and on moving
    tissue on through the tracker's anchor (its drawn frame -> the last one). Colours:
    OpenCV's inferno map from 0 to ``full_scale_j_cm2`` (default the limit, else the peak);
    cells without dose are transparent, the others 40-85 % opaque with the fluence.
    """
    import cv2

    w, h = (int(x) for x in size_px)
    F = tracker.map.fluence_j_cm2.copy()
    m = tracker.map
    scale = full_scale_j_cm2 or m.max_fluence_j_cm2 or float(F.max())
    rgba = np.zeros((h, w, 4), np.uint8)
    if not scale or not np.isfinite(scale) or scale <= 0:
        return rgba
    level = np.clip(F / scale, 0.0, 1.0)
    bgr = cv2.applyColorMap((level * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    alpha = np.where(F > 0, 102 + 115 * level, 0).astype(np.uint8)
    grid = np.dstack([bgr[..., ::-1], alpha])  # RGBA
    # grid index (i, j) -> tissue mm of the cell centre -> image pixel
    A = np.array([[m.cell_mm, 0.0, m.origin[0] + 0.5 * m.cell_mm],
                  [0.0, m.cell_mm, m.origin[1] + 0.5 * m.cell_mm],
                  [0.0, 0.0, 1.0]])
    H = tracker.stereo.tissue2image(camera) @ A
    anchor = tracker.anchor
    if anchor is not None and camera in anchor.cameras:
        H = np.vstack([anchor.affine(camera), [0.0, 0.0, 1.0]]) @ H
    return cv2.warpPerspective(grid, H, (w, h), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))


def save_fluence(path, fluence_j_cm2: np.ndarray, *, origin_mm, cell_mm: float,
                 summary: dict) -> None:
    """Write a fluence map (a copy the caller made) as ``.npz``: ``fluence_j_cm2`` (ny, nx),
    ``origin_mm``, ``cell_mm`` and the JSON ``summary``; written to a temporary file first,
    so a reader never sees half a map."""
    import json
    import os
    from pathlib import Path

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, fluence_j_cm2=np.asarray(fluence_j_cm2, np.float32),
                            origin_mm=np.asarray(origin_mm, float), cell_mm=float(cell_mm),
                            summary=json.dumps(summary))
    os.replace(tmp, p)


def load_fluence(path) -> dict:
    """What :func:`save_fluence` wrote: ``{fluence_j_cm2, origin_mm, cell_mm, summary}``."""
    import json

    with np.load(path) as d:
        return {"fluence_j_cm2": d["fluence_j_cm2"].astype(float),
                "origin_mm": d["origin_mm"], "cell_mm": float(d["cell_mm"]),
                "summary": json.loads(str(d["summary"]))}
