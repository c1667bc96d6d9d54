"""Weak calibration: fundamental matrices between the steering mirror and each camera.

The steering mirror is a "virtual camera" whose bearing is the beam direction ``m_z`` (eq.
13). Pointing the laser in known directions ``m_z_i`` and detecting the spot ``p_c,i`` in
camera ``c`` gives correspondences for ``m_z^T F_c x_c = 0`` (x_c = K^-1 p_c, any scale).
:func:`estimate_fundamental` fits F_c with OpenCV's normalised 8-point + RANSAC; the stereo
loop uses these estimates, never the bench's true poses.

A planar target is a critical surface for F (any ``[e]x H`` fits), so correspondences must
come from at least two depths: :func:`calibrate` points the laser at a calibration target
that is moved to several depths (``target_offsets_mm``), as with a step target on the bench.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .geometry import skew
from .stereo import MetricStereo, metric_stereo_from_scan

__all__ = [
    "CameraCalibration",
    "Calibration",
    "calibration_angles",
    "epipolar_residuals_px",
    "estimate_fundamental",
    "fundamental_from_pose",
    "rotation_from_fundamental",
]

# Pixels of the mirror's virtual camera: a fixed scale so RANSAC thresholds are in ~pixels.
_MIRROR_FOCAL_PX = 1000.0


def _mirror_pixels(m_z: np.ndarray) -> np.ndarray:
    z = np.asarray(m_z, float)
    return _MIRROR_FOCAL_PX * z[:, :2] / z[:, 2:3]


def _k_mirror() -> np.ndarray:
    return np.diag([_MIRROR_FOCAL_PX, _MIRROR_FOCAL_PX, 1.0])


def fundamental_from_pose(c_T_m: np.ndarray) -> np.ndarray:
    """Ground-truth F (3, 3) on bearings from the pose of the mirror frame in the camera frame:
    ``F = [m_t_c]x m_R_c`` (an essential matrix), unit Frobenius norm. For tests only."""
    m_T_c = np.linalg.inv(c_T_m)
    F = skew(m_T_c[:3, 3]) @ m_T_c[:3, :3]
    return F / np.linalg.norm(F)


def epipolar_residuals_px(F: np.ndarray, K: np.ndarray, m_z: np.ndarray, uv_px: np.ndarray
                          ) -> np.ndarray:
    """Distance (N,) in pixels from each detected spot ``uv_px`` (N, 2) to the epipolar line
    of its beam direction ``m_z`` (N, 3) in the camera image (``l = K^-T F^T m_z``)."""
    lines = np.asarray(m_z, float) @ F @ np.linalg.inv(K)  # rows: l^T = m_z^T F K^-1
    uv1 = np.column_stack([uv_px, np.ones(len(uv_px))])
    return np.abs(np.einsum("ij,ij->i", lines, uv1)) / np.linalg.norm(lines[:, :2], axis=1)


def estimate_fundamental(
    m_z: np.ndarray,
    uv_px: np.ndarray,
    K: np.ndarray,
    *,
    ransac_threshold_px: float = 0.5,
    confidence: float = 0.9999,
) -> tuple[np.ndarray, np.ndarray]:
    """F (3, 3) on bearings, ``m_z^T F x = 0``, and the RANSAC inlier mask (N,).

    Parameters
    ----------
    m_z : (N, 3) beam directions in the mirror frame (N >= 8).
    uv_px : (N, 2) spot pixels in the camera.
    K : (3, 3) camera intrinsics.
    """
    m_z = np.asarray(m_z, float)
    uv = np.asarray(uv_px, float)
    if m_z.ndim != 2 or m_z.shape[1] != 3:
        raise ValueError(f"m_z must have shape (N, 3), got {m_z.shape}")
    if uv.shape != (len(m_z), 2):
        raise ValueError(f"uv_px must have shape ({len(m_z)}, 2), got {uv.shape}")
    if len(m_z) < 8:
        raise ValueError(f"need at least 8 correspondences, got {len(m_z)}")
    if not (np.all(np.isfinite(m_z)) and np.all(np.isfinite(uv))):
        raise ValueError("m_z and uv_px must be finite")
    pm = _mirror_pixels(m_z)
    # OpenCV: points2^T F points1 = 0, so points1 = camera pixels, points2 = mirror pixels.
    F_px, mask = cv2.findFundamentalMat(
        uv, pm, cv2.FM_RANSAC, ransacReprojThreshold=ransac_threshold_px,
        confidence=confidence, maxIters=5000,
    )
    if F_px is None or F_px.shape != (3, 3):
        raise ValueError("fundamental matrix estimation failed (degenerate correspondences?)")
    inliers = mask.ravel().astype(bool)
    if inliers.sum() >= 8:  # refine on all inliers with the normalised 8-point algorithm
        F_ref, _ = cv2.findFundamentalMat(uv[inliers], pm[inliers], cv2.FM_8POINT)
        if F_ref is not None and F_ref.shape == (3, 3):
            F_px = F_ref
    F = _k_mirror().T @ F_px @ K
    return F / np.linalg.norm(F), inliers


def rotation_from_fundamental(F: np.ndarray, m_z: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Rough ``c_R_m`` (3, 3) from a bearing-space F (an essential matrix) with
    ``cv2.recoverPose`` (chirality from the correspondences); for the monocular law."""
    z = np.asarray(m_z, float)
    x = np.asarray(x, float)
    p_cam = x[:, :2] / x[:, 2:3]
    p_mir = z[:, :2] / z[:, 2:3]
    E = F / np.linalg.norm(F) * np.sqrt(2.0)
    _, m_R_c, _, _ = cv2.recoverPose(E, p_cam, p_mir, np.eye(3))
    return m_R_c.T


@dataclass
class CameraCalibration:
    """Weak calibration of one camera: F, the intrinsics it was computed with, and quality."""

    F: np.ndarray
    K: np.ndarray
    c_R_m: np.ndarray
    residual_rms_px: float
    residual_max_px: float
    n_points: int
    n_inliers: int


@dataclass
class Calibration:
    """F_left / F_right (+ F between the two cameras, for stereo target matching)."""

    cameras: dict[str, CameraCalibration]
    F_left_right: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    stereo: MetricStereo | None = None  # lengths in mm (servo.stereo); None: unknown

    def F(self, camera: str) -> np.ndarray:
        return self.cameras[camera].F

    def to_json(self) -> dict:
        def cam(c: CameraCalibration) -> dict:
            return {
                "F": c.F.tolist(), "K": c.K.tolist(), "c_R_m": c.c_R_m.tolist(),
                "residual_rms_px": c.residual_rms_px, "residual_max_px": c.residual_max_px,
                "n_points": c.n_points, "n_inliers": c.n_inliers,
            }
        return {
            "format": "laser-console/weak-calibration/1",
            "convention": "m_z^T F_c x_c = 0 on unit bearings x_c = K^-1 p / |K^-1 p|",
            "cameras": {k: cam(v) for k, v in self.cameras.items()},
            "F_left_right": None if self.F_left_right is None else self.F_left_right.tolist(),
            "meta": self.meta,
            "stereo": None if self.stereo is None else self.stereo.to_json(),
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2))

    @classmethod
    def from_json(cls, data: dict) -> Calibration:
        if data.get("format") != "laser-console/weak-calibration/1":
            raise ValueError("data is not a laser-console weak calibration (format key)")
        cams = {}
        for name, c in data["cameras"].items():
            cams[name] = CameraCalibration(
                F=np.array(c["F"], float), K=np.array(c["K"], float),
                c_R_m=np.array(c["c_R_m"], float), residual_rms_px=float(c["residual_rms_px"]),
                residual_max_px=float(c["residual_max_px"]), n_points=int(c["n_points"]),
                n_inliers=int(c["n_inliers"]),
            )
            if cams[name].F.shape != (3, 3) or cams[name].K.shape != (3, 3):
                raise ValueError(f"calibration of camera {name!r} has malformed matrices")
        flr = data.get("F_left_right")
        # Files written before metric stereo existed have no "stereo": lengths unknown.
        st = data.get("stereo")
        return cls(cams, None if flr is None else np.array(flr, float), data.get("meta", {}),
                   None if st is None else MetricStereo.from_json(st))

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        return cls.from_json(json.loads(Path(path).read_text()))


def calibration_angles(n_per_axis: int = 4, spread_rad: float = 0.05) -> np.ndarray:
    """A grid of mirror angles (n^2, 2) over +-spread_rad, spread over the workspace."""
    a = np.linspace(-spread_rad, spread_rad, n_per_axis)
    return np.array([(p, q) for p in a for q in a])


def calibrate(
    point_and_detect: Callable[[np.ndarray, float], tuple[np.ndarray, dict[str, Any]]],
    cameras: dict[str, np.ndarray],
    *,
    angles_rad: np.ndarray | None = None,
    target_offsets_mm: Sequence[float] = (-4.0, 0.0, 4.0),
) -> Calibration:
    """Run the weak calibration.

    Parameters
    ----------
    point_and_detect : ``f(angles_rad, target_offset_mm) -> (m_z, {camera: uv_px or None})``:
        points the laser (waits for it to settle), returns the known beam direction and the
        detected spot per camera. On hardware this drives the mirror and the detector.
    cameras : camera name -> K (3, 3).
    angles_rad : (K, 2) directions to visit (K >= 12); default a 4x4 grid.
    target_offsets_mm : depths of the calibration target (>= 2 distinct, see module doc).
    """
    angles = calibration_angles() if angles_rad is None else np.asarray(angles_rad, float)
    if angles.ndim != 2 or angles.shape[1] != 2 or len(angles) < 12:
        raise ValueError("angles_rad must have shape (K, 2) with K >= 12")
    if len(set(target_offsets_mm)) < 2:
        raise ValueError("target_offsets_mm needs at least two distinct depths")
    zs: list[np.ndarray] = []
    uvs: dict[str, list] = {c: [] for c in cameras}
    for offset in target_offsets_mm:
        for q in angles:
            m_z, seen = point_and_detect(q, float(offset))
            zs.append(m_z)
            for c in cameras:
                uvs[c].append(seen.get(c))
    zs_arr = np.array(zs)
    out: dict[str, CameraCalibration] = {}
    for c, K in cameras.items():
        ok = np.array([u is not None for u in uvs[c]])
        if ok.sum() < 12:
            raise ValueError(f"camera {c!r} saw the spot in only {ok.sum()} of {len(ok)} poses")
        uv = np.array([u for u in uvs[c] if u is not None], float)
        F, inl = estimate_fundamental(zs_arr[ok], uv, K)
        res = epipolar_residuals_px(F, K, zs_arr[ok][inl], uv[inl])
        xb = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K).T
        out[c] = CameraCalibration(
            F=F, K=np.asarray(K, float), c_R_m=rotation_from_fundamental(F, zs_arr[ok], xb),
            residual_rms_px=float(np.sqrt(np.mean(res**2))), residual_max_px=float(res.max()),
            n_points=int(ok.sum()), n_inliers=int(inl.sum()),
        )
    F_lr = None
    stereo = None
    if {"left", "right"} <= set(cameras):
        both = [i for i in range(len(zs)) if uvs["left"][i] is not None
                and uvs["right"][i] is not None]
        if len(both) >= 8:
            pl = np.array([uvs["left"][i] for i in both], float)
            pr = np.array([uvs["right"][i] for i in both], float)
            F_lr, _ = cv2.findFundamentalMat(pl, pr, cv2.FM_8POINT)  # pr^T F pl = 0, pixels
            offsets = np.repeat(np.asarray(target_offsets_mm, float), len(angles))[both]
            try:
                stereo = metric_stereo_from_scan(cameras["left"], cameras["right"], pl, pr,
                                                 offsets)
            except ValueError:
                stereo = None  # servoing needs none of it; lengths stay unknown
    return Calibration(out, F_lr, {"target_offsets_mm": list(target_offsets_mm),
                                   "n_directions": int(len(angles))}, stereo)
