"""Target and path planning: from a click or a drawn path in one image to checked goals.

:class:`TargetPlanner` turns what the surgeon clicked or drew in one camera into the pixels
of every camera of the mode (stereo: matched along the epipolar line), checks them (inside
the image, tissue visible, a good match, outside the no-fire zones, reachable by the beam
through the mirror) and builds the loop's goals. It reads only frames, the calibration and
the zones: no threads, no web code. A plan that cannot be honoured raises
:class:`PlanningError`: ``kind="invalid"`` for a malformed request (outside the image, too
many points, zero length...), ``kind="refused"`` for a well-formed one that cannot be
placed (not visible, no match, in a zone, unreachable).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from .calibration import Calibration
from .goals import Goal, LeadGoal, PathGoal, PointGoal, resample_polyline
from .loop import MODE_CAMERAS
from .matching import match_along_epipolar
from .patterns import PatternSpec
from .reach import beam_direction_for_targets, field_of_view_mask, mirror_angles_for
from .timing import MirrorLimits

__all__ = ["PlanningError", "PlanningOptions", "TargetPlanner", "ZoneChecker"]

Mode = Literal["mono", "stereo"]
#: ``zone_violation(pixels)``: None, or (zone with ``id`` and ``camera``, index, ...) of the
#: first point (of a point or of paths (N, 2) per camera) inside a no-fire zone.
ZoneChecker = Callable[[Mapping[str, np.ndarray]], Any]


class PlanningError(Exception):
    """A target or path that cannot be planned.

    Parameters
    ----------
    reason : str
        What is wrong, for the surgeon.
    kind : {"invalid", "refused"}
        ``"invalid"``: a malformed request (an API answers 422); ``"refused"``: well formed
        but it cannot be placed there (409).
    """

    def __init__(self, reason: str, *, kind: Literal["invalid", "refused"]) -> None:
        super().__init__(reason)
        self.reason = reason
        self.kind = kind


@dataclass(frozen=True)
class PlanningOptions:
    """Limits and matching settings of the planner (see ``app.runtime.ConsoleOptions``)."""

    match_min_score: float = 0.3
    match_search_px: float = 40.0
    max_path_points: int = 2000
    max_path_length_px: float = 4000.0
    max_speed_px_s: float = 2000.0
    path_step_px: float = 2.0
    nominal_px_per_mm: float = 20.8


def _running_median(values: np.ndarray, width: int) -> np.ndarray:
    """Running median (N, k) over ``width`` rows, shrinking at the ends."""
    half = width // 2
    return np.array([np.median(values[max(0, i - half):i + half + 1], axis=0)
                     for i in range(len(values))])


def _shows_tissue(image: np.ndarray, uv: np.ndarray) -> bool:
    """Whether the pixel nearest ``uv`` (clamped to the image) shows lit tissue."""
    mask = field_of_view_mask(image)
    h, w = mask.shape
    u = min(max(int(round(uv[0])), 0), w - 1)
    v = min(max(int(round(uv[1])), 0), h - 1)
    return bool(mask[v, u])


def _other(camera: str) -> str:
    return "right" if camera == "left" else "left"


class TargetPlanner:
    """Plans targets and paths clicked or drawn in one camera.

    Parameters
    ----------
    calibration : Calibration
        Weak calibration (intrinsics, F per camera, F between the cameras).
    image_size_px : mapping
        Camera -> (width, height), px.
    kinematics : object
        The tip/tilt mirror's kinematics (:func:`servo.reach.mirror_angles_for`).
    angle_limit_rad : float
        The mirror's angle limit: targets needing more are unreachable.
    zone_violation : callable
        The no-fire zone check (:data:`ZoneChecker`).
    options : PlanningOptions
        Limits and matching settings.
    """

    def __init__(self, calibration: Calibration, *, image_size_px: Mapping[str, tuple[int, int]],
                 kinematics: Any, angle_limit_rad: float, zone_violation: ZoneChecker,
                 options: PlanningOptions | None = None,
                 path_limits: MirrorLimits | None = None) -> None:
        self.calibration = calibration
        self.path_limits = path_limits  # the spot's speed and acceleration limits on paths
        self.image_size_px = dict(image_size_px)
        self.kinematics = kinematics
        self.angle_limit_rad = angle_limit_rad
        self.zone_violation = zone_violation
        self.options = options or PlanningOptions()

    # -- checks ---------------------------------------------------------------------------
    def check_camera(self, camera: str, *, mode: Mode) -> None:
        """Refused unless ``camera`` is used in ``mode``."""
        if camera not in MODE_CAMERAS[mode]:
            raise PlanningError(f"camera {camera!r} is not used in {mode} mode", kind="refused")

    def check_in_image(self, camera: str, uv: np.ndarray, *, what: str = "point") -> None:
        """Invalid unless ``uv`` lies in ``camera``'s image (pixel centres from 0)."""
        w, h = self.image_size_px[camera]
        if not (-0.5 <= uv[0] <= w - 0.5 and -0.5 <= uv[1] <= h - 0.5):
            raise PlanningError(f"{what} ({uv[0]:.1f}, {uv[1]:.1f}) is outside the {w}x{h} "
                                f"{camera} image", kind="invalid")

    def validate_points(self, camera: str, points: Sequence[Sequence[float]], *,
                        what: str = "point") -> np.ndarray:
        """(N, 2) finite pixels inside ``camera``'s image, at most ``max_path_points``."""
        pts = np.asarray(points, float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
            raise PlanningError("points must be a non-empty list of [u, v] pairs",
                                kind="invalid")
        if len(pts) > self.options.max_path_points:
            raise PlanningError(f"too many points ({len(pts)} > "
                                f"{self.options.max_path_points})", kind="invalid")
        if not np.all(np.isfinite(pts)):
            raise PlanningError("points must be finite numbers", kind="invalid")
        for i, p in enumerate(pts):
            self.check_in_image(camera, p, what=f"{what} {i}")
        return pts

    def F_pixels(self, lead: str) -> np.ndarray:
        """F in pixels from ``lead`` to the other camera: ``p_other^T F p_lead = 0``."""
        F = self.calibration.F_left_right
        if F is None:
            raise PlanningError("no left-right calibration: stereo targets unavailable",
                                kind="refused")
        return F if lead == "left" else F.T

    def check_reachable(self, pixels: Mapping[str, np.ndarray], *, label: str) -> None:
        """Refused unless the beam can reach ``pixels`` within the mirror's angle limit."""
        cal = self.calibration
        K = {c: cal.cameras[c].K for c in pixels}
        F = {c: cal.F(c) for c in pixels}
        c_R_m = cal.cameras["left"].c_R_m if "left" in cal.cameras else None
        z = beam_direction_for_targets(dict(pixels), K, F, c_R_m)
        q = mirror_angles_for(self.kinematics, z)
        limit = self.angle_limit_rad
        if q is None or np.max(np.abs(q)) > limit:
            need = "none" if q is None else f"{np.degrees(np.max(np.abs(q))):.2f} deg"
            raise PlanningError(f"{label} is not reachable by the beam through the mirror "
                                f"(mirror angle needed {need}, limit "
                                f"{np.degrees(limit):.2f} deg)", kind="refused")

    # -- planning -------------------------------------------------------------------------
    def resolve(self, camera: str, uv: np.ndarray, frames: Mapping[str, np.ndarray], *,
                mode: Mode, label: str = "target") -> dict[str, np.ndarray]:
        """Pixels per camera of ``mode`` for a desired spot clicked in ``camera``."""
        if not _shows_tissue(frames[camera], uv):
            raise PlanningError(f"{label} is not visible: no tissue seen through the "
                                f"auxiliary mirror there in the {camera} image", kind="refused")
        pixels = {camera: uv}
        if mode == "stereo":
            other = _other(camera)
            m = match_along_epipolar(frames[camera], uv, frames[other], self.F_pixels(camera),
                                     search_centre_px=uv,
                                     search_half_px=self.options.match_search_px)
            if m is None or m.score < self.options.match_min_score:
                score = "none" if m is None else f"{m.score:.2f}"
                raise PlanningError(f"no stereo match for the {label} in the {other} "
                                    f"image (correlation {score})", kind="refused")
            if not _shows_tissue(frames[other], m.uv_px):
                raise PlanningError(f"{label} is not visible in the {other} image",
                                    kind="refused")
            pixels[other] = m.uv_px
        hit = self.zone_violation(pixels)
        if hit is not None:
            raise PlanningError(f"{label} lies in no-fire zone {hit[0].id} "
                                f"({hit[0].camera} image)", kind="refused")
        self.check_reachable(pixels, label=label)
        return pixels

    def goal_for(self, camera: str, pixels: Mapping[str, np.ndarray], *, mode: Mode) -> Goal:
        """The point goal of resolved ``pixels`` (stereo: led by ``camera``)."""
        if mode == "stereo":
            return LeadGoal(PointGoal(dict(pixels)), camera, _other(camera),
                            self.F_pixels(camera))
        return PointGoal(dict(pixels))

    def plan_target(self, camera: str, u: float, v: float, frames: Mapping[str, np.ndarray],
                    *, mode: Mode) -> tuple[dict[str, np.ndarray], Goal]:
        """A click: its pixels per camera and its goal."""
        self.check_camera(camera, mode=mode)
        uv = np.array([u, v], float)
        self.check_in_image(camera, uv)
        pixels = self.resolve(camera, uv, frames, mode=mode)
        return pixels, self.goal_for(camera, pixels, mode=mode)

    def plan_targets(self, camera: str, points: Sequence[Sequence[float]],
                     frames: Mapping[str, np.ndarray], *, mode: Mode
                     ) -> tuple[list[dict[str, np.ndarray]], list[Goal]]:
        """Targets visited in order: all resolved, or an error for the first that is not."""
        self.check_camera(camera, mode=mode)
        pts = self.validate_points(camera, points)
        resolved = [self.resolve(camera, p, frames, mode=mode, label=f"target {i}")
                    for i, p in enumerate(pts)]
        return resolved, [self.goal_for(camera, px, mode=mode) for px in resolved]

    def px_per_mm(self, camera: str, uv_px: Sequence[float] | None = None) -> float:
        """The image scale (px/mm on the tissue) at ``uv_px`` of ``camera``: from the
        calibration's metric stereo (:meth:`servo.stereo.MetricStereo.px_per_mm`), else
        ``nominal_px_per_mm`` (also without a pixel)."""
        stereo = self.calibration.stereo
        if stereo is None or uv_px is None or camera not in ("left", "right"):
            return self.options.nominal_px_per_mm
        scale = stereo.px_per_mm(camera, np.asarray(uv_px, float))
        return scale if math.isfinite(scale) and scale > 0 else self.options.nominal_px_per_mm

    def speed_px_s(self, *, speed_px_s: float | None = None,
                   speed_mm_s: float | None = None, camera: str = "left",
                   at_px: Sequence[float] | None = None) -> float:
        """The path speed in px/s from exactly one of px/s and mm/s (mm/s through the image
        scale at ``at_px`` of ``camera``, :meth:`px_per_mm`; a path given in mm/s is then
        run at that speed on the tissue segment by segment, :meth:`path_goals`)."""
        if (speed_px_s is None) == (speed_mm_s is None):
            raise PlanningError("give exactly one of speed_px_s and speed_mm_s", kind="invalid")
        if speed_px_s is not None:
            return speed_px_s
        return speed_mm_s * self.px_per_mm(camera, at_px)

    def tissue_mm(self, paths: Mapping[str, np.ndarray], *, lead: str) -> np.ndarray | None:
        """Tissue coordinates (N, 2) mm of a planned path's vertices: the lead image's rays
        through the calibrated tissue plane (:meth:`servo.stereo.MetricStereo.image2tissue_mm`),
        in mono and stereo; None without metric stereo.

        Not the triangulation of the two planned polylines: the other image's polyline is
        matched every few pixels and interpolated, about 1 px off the true correspondence
        here and there, and at a 5 mm baseline (disparity ~100 px) that made a path's
        length 3.7-5 % short against ray tracing; through the plane it is within 0.4 %
        (``tests/test_planning.py``)."""
        stereo = self.calibration.stereo
        if stereo is None:
            return None
        return stereo.image2tissue_mm(lead, np.asarray(paths[lead], float))

    def pattern_polyline(self, *, kind: str, center: Sequence[float], camera: str = "left",
                         size_px: float | None = None, size_mm: float | None = None,
                         angle_deg: float = 0.0, spacing_px: float = 10.0, passes: int = 1,
                         sweep_deg: float = 180.0, polygon: Sequence[Sequence[float]] | None
                         = None, speed_px_s: float | None = None,
                         speed_mm_s: float | None = None) -> tuple[np.ndarray, float]:
        """A scan pattern (:class:`servo.patterns.PatternSpec`) as an image polyline (N, 2)
        and its speed (px/s); mm sizes and speeds through the image scale at its centre in
        ``camera`` (:meth:`px_per_mm`). Invalid
        (naming the field) for out-of-range parameters, or a speed above what the mirror
        can follow (:attr:`path_limits`)."""
        speed = self.speed_px_s(speed_px_s=speed_px_s, speed_mm_s=speed_mm_s, camera=camera,
                                at_px=center if kind != "raster" else
                                (np.mean(np.asarray(polygon, float), axis=0)
                                 if polygon else None))
        if kind == "raster":
            if size_px is not None or size_mm is not None:
                raise PlanningError("a raster takes its size from polygon: no size_px/size_mm",
                                    kind="invalid")
            size = 0.0
        elif (size_px is None) == (size_mm is None):
            raise PlanningError("give exactly one of size_px and size_mm", kind="invalid")
        else:
            size = (size_px if size_px is not None
                    else size_mm * self.px_per_mm(camera, center))
        limit = (self.path_limits.max_speed_px_s if self.path_limits is not None
                 else self.options.max_speed_px_s)
        try:
            spec = PatternSpec(kind=kind, center=tuple(center), size_px=float(size),
                               angle_deg=angle_deg, spacing_px=spacing_px, passes=passes,
                               speed_px_s=float(speed), sweep_deg=sweep_deg,
                               polygon=None if polygon is None else tuple(map(tuple, polygon)),
                               max_speed_px_s=limit)
            pts = spec.polyline()
        except ValueError as exc:
            raise PlanningError(str(exc), kind="invalid") from exc
        if len(pts) > self.options.max_path_points:  # fine arcs: the path is resampled anyway
            pts = resample_polyline(pts, self.options.path_step_px)
        return pts, float(speed)

    def plan_path(self, camera: str, points: Sequence[Sequence[float]], speed_px_s: float,
                  frames: Mapping[str, np.ndarray], *, mode: Mode
                  ) -> tuple[dict[str, np.ndarray], float]:
        """Resample (every ``path_step_px``), check and match a drawn path.

        Returns
        -------
        paths : dict
            Camera -> (N, 2) path, px (stereo: the other camera's matched vertex by vertex).
        speed_px_s : float
            The spot speed.
        """
        opts = self.options
        self.check_camera(camera, mode=mode)
        pts = self.validate_points(camera, points)
        if len(pts) < 2:
            raise PlanningError("a path needs at least 2 points", kind="invalid")
        if not (math.isfinite(speed_px_s) and 0 < speed_px_s <= opts.max_speed_px_s):
            raise PlanningError(f"speed must be in (0, {opts.max_speed_px_s}] px/s",
                                kind="invalid")
        length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
        if length > opts.max_path_length_px:
            # Matching costs ~0.5 ms per px of path in the request thread: keep it bounded.
            raise PlanningError(f"the path is too long ({length:.0f} px > "
                                f"{opts.max_path_length_px:.0f} px)", kind="invalid")
        lead = resample_polyline(pts, opts.path_step_px)
        if len(lead) < 2:
            raise PlanningError("the path has zero length", kind="invalid")
        paths = {camera: lead}
        if mode == "stereo":
            other = _other(camera)
            # Match every few px (texture changes slowly) and interpolate between.
            idx = np.unique(np.r_[np.arange(0, len(lead), 4), len(lead) - 1])
            matched = []
            for k in idx:
                pix = self.resolve(camera, lead[k], frames, mode=mode, label=f"path point {k}")
                matched.append(pix[other])
            # The disparity varies smoothly along a path: a running median over the matched
            # offsets rejects the odd wrong match before interpolating.
            offsets = np.array(matched) - lead[idx]
            offsets = _running_median(offsets, 5)
            paths[other] = lead + np.column_stack(
                [np.interp(np.arange(len(lead)), idx, offsets[:, j]) for j in range(2)])
        else:
            for k in range(0, len(lead), 4):
                self.resolve(camera, lead[k], frames, mode=mode, label=f"path point {k}")
        hit = self.zone_violation(paths)
        if hit is not None:
            zone, i, _ = hit
            raise PlanningError(f"the path crosses no-fire zone {zone.id} ({zone.camera} "
                                f"image) at {paths[zone.camera][i].round(1).tolist()}",
                                kind="refused")
        return paths, float(speed_px_s)

    def path_goals(self, camera: str, paths: Mapping[str, np.ndarray], speed_px_s: float, *,
                   mode: Mode, speed_mm_s: float | None = None,
                   tissue_mm: np.ndarray | None = None) -> list[Goal]:
        """The goals of a planned path: move to its start, then follow it with the speed
        profile of :attr:`path_limits` (slowing down at corners, never cutting them).
        With ``speed_mm_s`` and metric stereo, each segment runs at that speed on the tissue
        (:meth:`servo.goals.PathGoal.on_tissue`; ``tissue_mm``: the vertices' tissue
        coordinates when the caller has them from :meth:`tissue_mm` already). Invalid when
        the speed is above what the mirror can follow."""
        start = {c: p[0] for c, p in paths.items()}
        mm = None
        if speed_mm_s is not None:
            mm = tissue_mm if tissue_mm is not None else self.tissue_mm(paths, lead=camera)
        try:
            if mm is not None:
                path_goal = PathGoal.on_tissue(dict(paths), mm, speed_mm_s, lead=camera,
                                               limits=self.path_limits)
            else:
                path_goal = PathGoal(dict(paths), speed_px_s, lead=camera,
                                     limits=self.path_limits)
        except ValueError as exc:
            raise PlanningError(str(exc), kind="invalid") from exc
        if mode == "stereo":
            other = _other(camera)
            F = self.F_pixels(camera)
            return [LeadGoal(PointGoal(start), camera, other, F),
                    LeadGoal(path_goal, camera, other, F)]
        return [PointGoal(start), path_goal]
