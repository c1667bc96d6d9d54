"""Calibration of a bench (simulated or real) through the :class:`servo.devices.Bench` protocol.

Only what a real bench offers is used: the camera set's frames (with their sequence numbers),
the mirror driver (command, settled, measured angles, hold), ``bench.advance`` and
``bench.m_z``. No ground truth, no rig, no ``bench.calibrate()``.

One automatic scan of the aiming spot gives both

- the **weak calibration** of the stereo law (eqs. 31-38): ``F_c`` with ``m_z^T F_c x_c = 0``
  per camera (the steering mirror as a virtual camera, eq. 13) and ``F`` between the two
  cameras, fitted by :func:`servo.calibration.calibrate` (normalised 8-point + RANSAC). A
  planar target is a critical surface for ``F`` (any ``[e]x H`` fits it), so the scan is
  repeated at two or more depths of the target: ``change_depth(k, offset_mm)`` is called
  before each pass (a prompt to the operator on a real bench, a shift of the tissue in
  simulation);
- the **mirror identification**: the image Jacobian ``d(u, v) / d(tip, tilt)`` (px/rad) per
  camera, from which the axis gains, the handedness (sign of its determinant) and the
  cross-coupling of the two axes (how far their image directions are from orthogonal) are
  reported. A scan whose spot did not move, moved along one line only (an axis not wired) or
  was lost too often is refused with a ``ValueError`` that says so.

The mirror is returned to where it was and held at the end, whatever fails; the treatment
laser is never switched on (a bench whose treatment laser emits is refused).

:func:`save_calibration` writes the result atomically; :func:`load_calibration` reads it back
and refuses (:class:`CalibrationRejected`) a file that is missing, malformed, made for other
cameras or outside its :class:`CalibrationLimits`.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .calibration import Calibration, calibrate, calibration_angles
from .detect import SpotDetector
from .devices import Bench, Frame

__all__ = [
    "AxisIdentification",
    "BenchCalibrationResult",
    "CalibrationLimits",
    "CalibrationRejected",
    "CameraQuality",
    "calibrate_bench",
    "depth_offsets_mm",
    "load_calibration",
    "save_calibration",
]

_AXES = ("tip", "tilt")


class CalibrationRejected(ValueError):
    """A calibration file that must not be used (missing, malformed, other cameras, or outside
    its quality limits); the message says which and what to do."""


@dataclass(frozen=True)
class CalibrationLimits:
    """Quality a calibration must meet before the console servos with it.

    Defaults:

    - ``max_epipolar_rms_px = 0.5``: the detector's centroid noise is about 0.05 px on the
      simulated bench and a few tenths of a pixel on a real one; an RMS over half a pixel
      means a bad fit (a moved camera, a mismatched spot) rather than noise. It is a quarter
      of the interlock's 2 px firing tolerance.
    - ``max_epipolar_px = 2.0``: no inlier may be off its epipolar line by the whole firing
      tolerance (2 px, README "Treatment laser").
    - ``min_points = 24``: three times the 8-point minimum, i.e. the default scan (16
      directions x 3 depths = 48 points) with half of it lost or rejected.
    - ``max_lr_rms_px = 1.0``: the left-right F only matches clicked targets (+-40 px search
      along the line), so it is allowed twice the per-camera figure.
    """

    max_epipolar_rms_px: float = 0.5
    max_epipolar_px: float = 2.0
    min_points: int = 24
    max_lr_rms_px: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_epipolar_rms_px", "max_epipolar_px", "max_lr_rms_px"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        if not (isinstance(self.min_points, int) and self.min_points >= 8):
            raise ValueError(f"min_points must be an integer >= 8, got {self.min_points!r}")

    def violations(self, quality: Mapping[str, Any]) -> list[str]:
        """Plain sentences, one per limit not met by ``quality`` (a result's ``quality``
        JSON); empty when every limit is met."""
        out: list[str] = []
        cams = quality.get("cameras", {})
        if not cams:
            return ["the quality figures list no camera"]
        for c, q in cams.items():
            rms, mx, n = q["epipolar_rms_px"], q["epipolar_max_px"], q["n_used"]
            if not rms <= self.max_epipolar_rms_px:
                out.append(f"camera {c!r}: epipolar RMS {rms:.3f} px > "
                           f"{self.max_epipolar_rms_px:g} px")
            if not mx <= self.max_epipolar_px:
                out.append(f"camera {c!r}: epipolar max {mx:.3f} px > {self.max_epipolar_px:g} px")
            if not n >= self.min_points:
                out.append(f"camera {c!r}: {n} points used < {self.min_points}")
        lr = quality.get("left_right")
        if lr is not None and not lr["epipolar_rms_px"] <= self.max_lr_rms_px:
            out.append(f"left-right: epipolar RMS {lr['epipolar_rms_px']:.3f} px > "
                       f"{self.max_lr_rms_px:g} px")
        return out


@dataclass(frozen=True)
class AxisIdentification:
    """The mirror as one camera sees it, from the scan.

    Attributes
    ----------
    jacobian_px_per_rad : (2, 2) ``d(u, v) / d(tip, tilt)`` at the scan centre (px/rad of
        mechanical angle), columns tip and tilt; the mean over the depth passes.
    gain_px_per_rad : (2,) norm of each column: how fast each axis moves the spot.
    direction_deg : (2,) image direction of each axis (atan2(dv, du), degrees; v is down).
    handedness : +1 when (tip, tilt) map to the image's (u, v) orientation (det J > 0), -1
        when mirrored (a swapped or inverted axis).
    axes_angle_deg : angle between the two axes' image directions (degrees, 0..180).
    coupling_deg : ``|90 - axes_angle_deg|``: how far from orthogonal they are.
    span_px : largest extent of the detected spots over one depth pass (px).
    n_detected, n_lost : scan points where the spot was / was not detected.
    """

    jacobian_px_per_rad: np.ndarray
    gain_px_per_rad: np.ndarray
    direction_deg: np.ndarray
    handedness: int
    axes_angle_deg: float
    coupling_deg: float
    span_px: float
    n_detected: int
    n_lost: int

    def to_json(self) -> dict:
        return {
            "jacobian_px_per_rad": np.round(self.jacobian_px_per_rad, 3).tolist(),
            "gain_px_per_rad": {a: round(float(g), 3) for a, g in zip(_AXES, self.gain_px_per_rad,
                                                                       strict=True)},
            "direction_deg": {a: round(float(d), 3) for a, d in zip(_AXES, self.direction_deg,
                                                                     strict=True)},
            "handedness": self.handedness,
            "axes_angle_deg": round(self.axes_angle_deg, 3),
            "coupling_deg": round(self.coupling_deg, 3),
            "span_px": round(self.span_px, 3),
            "n_detected": self.n_detected,
            "n_lost": self.n_lost,
        }


@dataclass(frozen=True)
class CameraQuality:
    """Epipolar quality of one camera's F (px, on the RANSAC inliers)."""

    epipolar_rms_px: float
    epipolar_max_px: float
    n_used: int
    n_rejected: int
    n_lost: int

    def to_json(self) -> dict:
        return {"epipolar_rms_px": round(self.epipolar_rms_px, 4),
                "epipolar_max_px": round(self.epipolar_max_px, 4),
                "n_used": self.n_used, "n_rejected": self.n_rejected, "n_lost": self.n_lost}


@dataclass
class BenchCalibrationResult:
    """What :func:`calibrate_bench` found.

    Attributes
    ----------
    calibration : the weak calibration (``F_c`` per camera, ``F_left_right``).
    quality : camera -> :class:`CameraQuality`.
    mirror : camera -> :class:`AxisIdentification`.
    left_right_rms_px : RMS distance (px) of the right spots to the epipolar lines of the left
        ones under ``F_left_right`` (None without two cameras).
    max_tracking_error_rad : largest |measured - commanded| angle over the scan (rad).
    scan : the raw scan (``angles_rad`` (N, 2) commanded, ``m_z`` (N, 3), ``offset_mm`` (N,),
        ``uv_px`` camera -> (N, 2) with NaN where lost, ``output_v`` (N, 2) the driver's
        output in its own unit), for plots and tests.
    """

    calibration: Calibration
    quality: dict[str, CameraQuality]
    mirror: dict[str, AxisIdentification]
    left_right_rms_px: float | None
    max_tracking_error_rad: float
    scan: dict[str, Any] = field(default_factory=dict, repr=False)

    def quality_json(self) -> dict:
        return {
            "cameras": {c: q.to_json() for c, q in self.quality.items()},
            "left_right": None if self.left_right_rms_px is None
            else {"epipolar_rms_px": round(self.left_right_rms_px, 4)},
            "mirror": {c: m.to_json() for c, m in self.mirror.items()},
            "max_tracking_error_rad": self.max_tracking_error_rad,
        }

    def to_json(self) -> dict:
        """The :meth:`servo.calibration.Calibration.to_json` document plus ``quality``."""
        out = self.calibration.to_json()
        out["quality"] = self.quality_json()
        return out

    def violations(self, limits: CalibrationLimits | None = None) -> list[str]:
        """Limits not met (see :meth:`CalibrationLimits.violations`)."""
        return (limits or CalibrationLimits()).violations(self.quality_json())


def depth_offsets_mm(n_depths: int, step_mm: float = 4.0) -> tuple[float, ...]:
    """``n_depths`` target offsets (mm) centred on 0, ``step_mm`` apart: 3 -> (-4, 0, 4)."""
    if not (isinstance(n_depths, int) and n_depths >= 2):
        raise ValueError(f"n_depths must be an integer >= 2 (a plane is critical for F), "
                         f"got {n_depths!r}")
    if not (math.isfinite(step_mm) and step_mm > 0):
        raise ValueError(f"step_mm must be positive and finite, got {step_mm!r}")
    return tuple(float(step_mm * (k - (n_depths - 1) / 2)) for k in range(n_depths))


# -- the scan ----------------------------------------------------------------------------------

class _Stepper:
    """Lets time pass on the bench: one ``bench.advance(dt_s)`` then ``sleep(dt_s)`` per step,
    deadlines on ``clock``."""

    def __init__(self, bench: Bench, dt_s: float, clock: Callable[[], float],
                 sleep: Callable[[float], None], tol_rad: float = 1e-5) -> None:
        self.bench, self.dt_s, self.clock, self.sleep = bench, dt_s, clock, sleep
        self.tol_rad = tol_rad

    def step(self) -> float:
        self.bench.advance(self.dt_s)
        self.sleep(self.dt_s)
        return self.clock()

    def settle(self, settle_s: float, timeout_s: float) -> bool:
        """Until the driver has been settled for ``settle_s``; False at the timeout."""
        t0 = self.clock()
        since: float | None = None
        while True:
            now = self.step()
            if self.bench.driver.settled(self.tol_rad):
                since = now if since is None else since
                if now - since >= settle_s:
                    return True
            else:
                since = None
            if now - t0 > timeout_s:
                return False

    def new_frames(self, seen: Mapping[str, int], timeout_s: float) -> dict[str, Frame]:
        """Frames of every camera with a ``seq`` greater than ``seen``'s."""
        t0 = self.clock()
        while True:
            frames = self.bench.cameras.grab()
            missing = [c for c in seen if c not in frames]
            if missing:
                raise RuntimeError(f"camera(s) {missing} delivered no frame")
            if all(frames[c].seq > s for c, s in seen.items()):
                return frames
            if self.step() - t0 > timeout_s:
                stale = [c for c, s in seen.items() if frames[c].seq <= s]
                raise RuntimeError(f"camera(s) {stale} delivered no new frame within "
                                   f"{timeout_s:g} s")


def _identify(angles: np.ndarray, offsets: np.ndarray, uv: np.ndarray) -> AxisIdentification:
    """Image Jacobian of one camera from the scan (NaN rows: spot lost).

    Per depth pass, ``uv = a + J (q - q_c) + quadratic terms`` by least squares (affine only
    with fewer than 10 points); J is the mean over the passes, weighted by their points."""
    ok = np.all(np.isfinite(uv), axis=1)
    Js, ws = [], []
    q_c = angles.mean(axis=0)
    for off in np.unique(offsets):
        sel = ok & (offsets == off)
        n = int(sel.sum())
        if n < 3:
            continue
        d = angles[sel] - q_c
        cols = [np.ones(n), d[:, 0], d[:, 1]]
        if n >= 10:
            cols += [d[:, 0] ** 2, d[:, 0] * d[:, 1], d[:, 1] ** 2]
        A = np.column_stack(cols)
        coef, *_ = np.linalg.lstsq(A, uv[sel], rcond=None)
        Js.append(coef[1:3].T)  # rows u, v; columns tip, tilt
        ws.append(n)
    J = np.average(Js, axis=0, weights=ws) if Js else np.zeros((2, 2))
    gains = np.linalg.norm(J, axis=0)
    dirs = np.degrees(np.arctan2(J[1], J[0]))
    cosang = float(J[:, 0] @ J[:, 1] / max(gains[0] * gains[1], 1e-300))
    ang = math.degrees(math.acos(max(-1.0, min(1.0, cosang))))
    span = 0.0  # within one depth pass: a depth change alone moves the spot (parallax)
    for off in np.unique(offsets):
        pts = uv[ok & (offsets == off)]
        if len(pts):
            span = max(span, float(np.max(np.linalg.norm(pts[:, None] - pts[None], axis=2))))
    return AxisIdentification(
        jacobian_px_per_rad=J, gain_px_per_rad=gains, direction_deg=dirs,
        handedness=1 if np.linalg.det(J) >= 0 else -1, axes_angle_deg=ang,
        coupling_deg=abs(90.0 - ang), span_px=span, n_detected=int(ok.sum()),
        n_lost=int((~ok).sum()),
    )


def _refuse_bad_scan(ident: Mapping[str, AxisIdentification], *, max_lost_fraction: float,
                     min_span_px: float, min_axis_ratio: float, min_axes_angle_deg: float
                     ) -> None:
    for c, m in ident.items():
        n = m.n_detected + m.n_lost
        if m.n_lost > max_lost_fraction * n:
            raise ValueError(
                f"camera {c!r} lost the spot at {m.n_lost} of {n} scan points (more than "
                f"{max_lost_fraction:.0%}): is the aiming laser on, the view occluded, the "
                f"target in the image?")
    for c, m in ident.items():
        if m.span_px < min_span_px:
            raise ValueError(
                f"the spot did not move in camera {c!r} (span {m.span_px:.2f} px over the "
                f"scan, less than {min_span_px:g} px): the mirror does not follow its "
                f"commands (driver not enabled, output not wired?)")
    for c, m in ident.items():
        g = m.gain_px_per_rad
        for k in (0, 1):
            if g[k] < min_axis_ratio * g[1 - k]:
                raise ValueError(
                    f"the spot moved along one line only in camera {c!r}: the {_AXES[k]} axis "
                    f"moves it by {g[k]:.0f} px/rad against {g[1 - k]:.0f} px/rad for "
                    f"{_AXES[1 - k]} (is the {_AXES[k]} axis wired?)")
        if min(m.axes_angle_deg, 180.0 - m.axes_angle_deg) < min_axes_angle_deg:
            raise ValueError(
                f"the spot moved along one line only in camera {c!r}: the two axes move it "
                f"in directions {m.axes_angle_deg:.1f} deg apart (both outputs wired to the "
                f"same axis?)")


def _lr_rms_px(F_lr: np.ndarray, uv_l: np.ndarray, uv_r: np.ndarray) -> float:
    """RMS distance (px) of the right spots to the lines ``F_lr p_l`` (``p_r^T F p_l = 0``)."""
    pl = np.column_stack([uv_l, np.ones(len(uv_l))])
    pr = np.column_stack([uv_r, np.ones(len(uv_r))])
    lines = pl @ F_lr.T
    d = np.abs(np.einsum("ij,ij->i", pr, lines)) / np.linalg.norm(lines[:, :2], axis=1)
    return float(np.sqrt(np.mean(d**2)))


def calibrate_bench(
    bench: Bench,
    *,
    detector: SpotDetector | None = None,
    angles_rad: np.ndarray | None = None,
    depths_mm: Sequence[float] = (-4.0, 0.0, 4.0),
    change_depth: Callable[[int, float], None] | None = None,
    settle_s: float = 0.05,
    settle_tol_rad: float = 1e-5,
    dt_s: float = 0.002,
    settle_timeout_s: float = 2.0,
    frame_timeout_s: float = 1.0,
    max_lost_fraction: float = 0.25,
    min_span_px: float = 5.0,
    min_axis_ratio: float = 0.2,
    min_axes_angle_deg: float = 15.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> BenchCalibrationResult:
    """Identify the mirror and fit the weak calibration of ``bench`` by scanning the spot.

    For each depth ``depths_mm[k]``: ``change_depth(k, depths_mm[k])`` (the target is at that
    offset, mm, along its normal from its first position), then for each direction
    ``angles_rad[i]``: command the mirror, let time pass until the driver has been settled
    for ``settle_s``, wait for a frame of every camera with a ``seq`` greater than the one
    seen then (so no frame exposed while moving is used), detect the spot (full-frame search)
    and read ``bench.m_z()``. Then the scan is checked (:class:`AxisIdentification`; refused
    when the spot was lost at more than ``max_lost_fraction`` of the points, spans less than
    ``min_span_px``, or moves along one line), and ``F_c`` (``m_z^T F_c x_c = 0``, eqs.
    31-33) and ``F_left_right`` are fitted by :func:`servo.calibration.calibrate`.

    Parameters
    ----------
    bench : an opened :class:`servo.devices.Bench`; its treatment laser must not emit.
    detector : spot detector (default :class:`servo.detect.SpotDetector`), reset before
        every detection.
    angles_rad : (N, 2) mechanical (tip, tilt) angles to visit, N >= 12 (default
        :func:`servo.calibration.calibration_angles`: a 4 x 4 grid over +-0.05 rad).
    depths_mm : target offsets (mm), at least two distinct (a plane is critical for F).
    change_depth : ``f(k, offset_mm)`` called before pass ``k``; must return once the target
        is at ``offset_mm`` (required: without it every pass would see the same plane).
    settle_s : dwell (s) after the driver reports settled.
    settle_tol_rad : tolerance (rad) passed to ``driver.settled`` (raise it for a position
        sensor noisier than 1e-5 rad).
    dt_s : period (s) of ``bench.advance`` while waiting (the loop period).
    settle_timeout_s, frame_timeout_s : deadlines (s, on ``clock``) for the mirror to settle
        and a new frame to arrive (``RuntimeError`` past them).
    max_lost_fraction, min_span_px, min_axis_ratio, min_axes_angle_deg : refusal thresholds
        of the scan (see :class:`AxisIdentification`).
    clock, sleep : time source (s) and sleep (s); inject a fake pair for a simulated bench.

    Returns
    -------
    BenchCalibrationResult

    Raises
    ------
    ValueError : bad arguments (named), a refused scan, a failed fit.
    RuntimeError : the mirror did not settle or a camera stopped delivering.
    """
    angles = calibration_angles() if angles_rad is None else np.asarray(angles_rad, float)
    if angles.ndim != 2 or angles.shape[1] != 2 or len(angles) < 12:
        raise ValueError(f"angles_rad must have shape (N, 2) with N >= 12, got {angles.shape}")
    if not np.all(np.isfinite(angles)):
        raise ValueError("angles_rad must be finite")
    limit = float(bench.driver.angle_limit_rad)
    if np.max(np.abs(angles)) > limit:
        raise ValueError(f"angles_rad reach {np.max(np.abs(angles)):.4f} rad, beyond the "
                         f"driver's limit {limit:.4f} rad")
    depths = tuple(float(d) for d in depths_mm)
    if len(set(depths)) < 2 or not all(math.isfinite(d) for d in depths):
        raise ValueError(f"depths_mm needs at least two distinct finite depths (a planar "
                         f"target is critical for F), got {depths_mm!r}")
    for name, v in (("settle_s", settle_s), ("settle_timeout_s", settle_timeout_s),
                    ("frame_timeout_s", frame_timeout_s)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be positive and finite, got {dt_s!r}")
    if not 0.0 <= max_lost_fraction < 1.0:
        raise ValueError(f"max_lost_fraction must be in [0, 1), got {max_lost_fraction!r}")
    if not callable(change_depth):
        raise ValueError("change_depth must be a callable f(k, offset_mm) that puts the target "
                         "at each depth (a planar target at one depth is critical for F)")
    if bench.treatment.emitting:
        raise ValueError("the treatment laser is emitting: calibration uses the aiming beam "
                         "only; put the laser in standby first")

    cams = bench.cameras
    names = list(cams.camera_names)
    Ks = {c: np.asarray(cams.intrinsics(c), float) for c in names}
    det = detector or SpotDetector()
    if not (math.isfinite(settle_tol_rad) and settle_tol_rad > 0):
        raise ValueError(f"settle_tol_rad must be positive and finite, got {settle_tol_rad!r}")
    stepper = _Stepper(bench, dt_s, clock, sleep, settle_tol_rad)
    n = len(angles) * len(depths)
    zs = np.full((n, 3), np.nan)
    uv = {c: np.full((n, 2), np.nan) for c in names}
    offs = np.repeat(np.array(depths), len(angles))
    q_cmd = np.tile(angles, (len(depths), 1))
    out_v = np.full((n, 2), np.nan)
    track_err = 0.0

    q_home = np.asarray(bench.driver.command_rad, float).copy()
    failed = True
    try:
        i = 0
        for k, off in enumerate(depths):
            if change_depth is not None:
                change_depth(k, off)
            for q in angles:
                bench.driver.command_angles(q)
                if not stepper.settle(settle_s, settle_timeout_s):
                    raise RuntimeError(f"the mirror did not settle within {settle_timeout_s:g} s "
                                       f"at angles {np.round(q, 4).tolist()} rad")
                seen = {c: f.seq for c, f in cams.grab().items() if c in names}
                frames = stepper.new_frames({c: seen.get(c, -1) for c in names},
                                            frame_timeout_s)
                zs[i] = bench.m_z()
                out_v[i] = bench.driver.status().output_v
                track_err = max(track_err, float(np.max(np.abs(
                    np.asarray(bench.driver.angles_rad, float) - q))))
                for c in names:
                    det.reset()
                    s = det.detect(frames[c].image)
                    if s is not None:
                        uv[c][i] = (s.u, s.v)
                i += 1
        failed = False
    finally:
        _return_mirror(bench, q_home, stepper, settle_timeout_s, raise_errors=not failed)

    ident = {c: _identify(q_cmd, offs, uv[c]) for c in names}
    _refuse_bad_scan(ident, max_lost_fraction=max_lost_fraction, min_span_px=min_span_px,
                     min_axis_ratio=min_axis_ratio, min_axes_angle_deg=min_axes_angle_deg)

    order = iter(range(n))

    def replay(q: np.ndarray, offset: float):  # the recorded scan, in calibrate()'s order
        j = next(order)
        if offs[j] != offset or not np.array_equal(q_cmd[j], q):
            raise RuntimeError("servo.calibration.calibrate visited the scan in another order")
        return zs[j], {c: None if np.isnan(uv[c][j, 0]) else uv[c][j] for c in names}

    cal = calibrate(replay, Ks, angles_rad=angles, target_offsets_mm=depths)
    quality = {}
    for c in names:
        cc = cal.cameras[c]
        quality[c] = CameraQuality(
            epipolar_rms_px=cc.residual_rms_px, epipolar_max_px=cc.residual_max_px,
            n_used=cc.n_inliers, n_rejected=cc.n_points - cc.n_inliers,
            n_lost=ident[c].n_lost)
    lr = None
    if cal.F_left_right is not None:
        both = np.all(np.isfinite(uv["left"]), axis=1) & np.all(np.isfinite(uv["right"]), axis=1)
        lr = _lr_rms_px(cal.F_left_right, uv["left"][both], uv["right"][both])
    sizes = {c: list(cams.image_size_px(c)) for c in names}
    cal.meta.update({
        "bench": bench.name,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "image_size_px": sizes,
        "angles_rad": np.round(angles, 6).tolist(),
    })
    return BenchCalibrationResult(
        calibration=cal, quality=quality, mirror=ident, left_right_rms_px=lr,
        max_tracking_error_rad=track_err,
        scan={"angles_rad": q_cmd, "m_z": zs, "offset_mm": offs, "uv_px": uv,
              "output_v": out_v},
    )


def _return_mirror(bench: Bench, q_home: np.ndarray, stepper: _Stepper, timeout_s: float, *,
                   raise_errors: bool) -> None:
    """Command ``q_home``, wait (bounded) for it, hold. Errors are raised only when no other
    error is on its way (``raise_errors``); the hold is always attempted."""
    try:
        try:
            bench.driver.command_angles(q_home)
            stepper.settle(0.0, timeout_s)
        finally:
            bench.driver.hold()
    except Exception:
        if raise_errors:
            raise


# -- files -------------------------------------------------------------------------------------

def save_calibration(path: str | os.PathLike, result: BenchCalibrationResult | Mapping) -> Path:
    """Write ``result`` (or its JSON document) to ``path`` atomically: a temporary file in the
    same folder, flushed and fsync'ed, then renamed over ``path``. Returns the path."""
    p = Path(path)
    doc = result.to_json() if isinstance(result, BenchCalibrationResult) else dict(result)
    text = json.dumps(doc, indent=2)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def load_calibration(
    path: str | os.PathLike,
    limits: CalibrationLimits | None = None,
    *,
    cameras: Mapping[str, np.ndarray] | Sequence[str] | None = None,
    k_rtol: float = 1e-3,
) -> Calibration:
    """The calibration in ``path``, checked.

    Parameters
    ----------
    path : a file written by :func:`save_calibration`.
    limits : quality limits (default :class:`CalibrationLimits`).
    cameras : the bench's cameras: names, or name -> K (3, 3); the file must hold exactly
        these cameras (and, with K, intrinsics equal within ``k_rtol``: F on bearings was
        computed with them). ``None`` skips the check.

    Raises
    ------
    CalibrationRejected : missing, malformed, other cameras, or outside ``limits``.
    """
    limits = limits or CalibrationLimits()
    p = Path(path)
    again = "run `python -m servo.calibrate --bench FILE`"
    if not p.is_file():
        raise CalibrationRejected(f"no calibration file at {p}: {again}")
    try:
        data = json.loads(p.read_text())
        cal = Calibration.from_json(data)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise CalibrationRejected(f"calibration file {p} is malformed ({e}): {again}") from e
    if cameras is not None:
        want = list(cameras)
        if set(want) != set(cal.cameras):
            raise CalibrationRejected(
                f"calibration file {p} is for cameras {sorted(cal.cameras)}, the bench has "
                f"{sorted(want)}: {again}")
        if isinstance(cameras, Mapping):
            for c, K in cameras.items():
                K = np.asarray(K, float)
                if K.shape != (3, 3) or not np.allclose(cal.cameras[c].K, K, rtol=k_rtol,
                                                        atol=0.0):
                    raise CalibrationRejected(
                        f"calibration file {p} was made with other intrinsics for camera "
                        f"{c!r} (K differs): {again}")
    quality = data.get("quality")
    if not isinstance(quality, Mapping) or not isinstance(quality.get("cameras"), Mapping):
        raise CalibrationRejected(f"calibration file {p} has no quality figures: {again}")
    try:
        bad = limits.violations(quality)
    except (KeyError, TypeError) as e:
        raise CalibrationRejected(f"calibration file {p} has malformed quality figures ({e}): "
                                  f"{again}") from e
    if set(quality["cameras"]) != set(cal.cameras):
        bad.append("the quality figures are not for the calibrated cameras")
    if bad:
        raise CalibrationRejected(f"calibration file {p} is outside its quality limits: "
                                  + "; ".join(bad) + f": {again}")
    return cal
