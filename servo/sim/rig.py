"""Bench model: laser, tip/tilt steering mirror, auxiliary mirror, tissue and cameras.

The default :func:`table2_rig` follows the paper's Table II: cameras 5 mm apart, auxiliary
mirror 25 mm in front of the steering mirror turned by -45 deg, vocal fold 28 mm from the
auxiliary mirror turned by +30 deg, two 640x480 cameras. Both the laser and the cameras work
*through the auxiliary mirror*.

World frame ``w`` (millimetres): origin midway between the cameras, ``w_z`` forward along the
endoscope, ``w_x`` from the left to the right camera, ``w_y`` down (so cameras looking along
``w_z`` have OpenCV axes). The steering mirror pivot sits 2.5 mm below the camera baseline so
that its epipolar lines in the two images cross at a wide angle (a pivot on the baseline
would make the stereo law of eq. 34 singular).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..geometry import (
    check_vector,
    pose_from_rotation_translation,
    pose_inverse,
    reflection_matrix,
    rotation_about_axis,
    transform_points,
    unit,
    world2image,
)
from ..mirror import TipTiltGeometry
from .surfaces import PlanarPatch, SphericalCap, Surface

__all__ = [
    "AuxMirror",
    "BeamTrace",
    "Camera",
    "LaserSource",
    "Rig",
    "SpotView",
    "look_at_rotation",
    "table2_rig",
]

CameraName = Literal["left", "right"]
BeamOutcome = Literal["hit", "missed_aux_mirror", "missed_tissue"]
Visibility = Literal["visible", "outside_aperture", "outside_image", "behind_camera",
                     "back_facing", "no_spot"]


def look_at_rotation(forward: np.ndarray, down_hint: np.ndarray) -> np.ndarray:
    """Rotation ``w_R_c`` of a camera whose optical axis (c_z) is ``forward`` and whose image
    rows (c_y) point along ``down_hint`` as closely as possible."""
    z = unit(forward, "forward")
    x = unit(np.cross(down_hint, z), "down_hint x forward")
    return np.column_stack([x, np.cross(z, x), z])


@dataclass
class Camera:
    """Pinhole camera (eq. 5).

    Parameters
    ----------
    name : "left" or "right".
    K : (3, 3) intrinsics in pixels.
    w_T_c : (4, 4) pose of the camera in the world frame.
    width_px, height_px : image size.
    defocus_px : extra Gaussian blur sigma of this camera's optics (makes the two cameras see
        different spot sizes, as in the paper's experiment).
    """

    name: str
    K: np.ndarray
    w_T_c: np.ndarray
    width_px: int = 640
    height_px: int = 480
    defocus_px: float = 0.0

    def __post_init__(self) -> None:
        self.c_T_w = pose_inverse(self.w_T_c)

    @property
    def centre_mm(self) -> np.ndarray:
        return self.w_T_c[:3, 3].copy()

    def project(self, w_X_mm: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of world points (N, 3) seen directly (no mirror); NaN behind."""
        return world2image(self.K, self.c_T_w, w_X_mm)

    def in_image(self, uv_px: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        uv = np.atleast_2d(uv_px)
        return (
            np.isfinite(uv).all(axis=1)
            & (uv[:, 0] >= -0.5 + margin_px)
            & (uv[:, 0] <= self.width_px - 0.5 - margin_px)
            & (uv[:, 1] >= -0.5 + margin_px)
            & (uv[:, 1] <= self.height_px - 0.5 - margin_px)
        )


@dataclass
class AuxMirror:
    """Planar auxiliary mirror with a rectangular aperture.

    Parameters
    ----------
    centre_mm : (3,) centre of the reflecting face.
    normal : (3,) unit normal of the reflecting face (towards the cameras).
    axis_s : (3,) in-plane axis of the first half size.
    half_size_mm : half extents of the aperture.
    """

    centre_mm: np.ndarray
    normal: np.ndarray
    axis_s: np.ndarray
    half_size_mm: tuple[float, float] = (9.0, 7.0)

    def __post_init__(self) -> None:
        self.centre_mm = check_vector(self.centre_mm, "centre_mm")
        self.normal = unit(check_vector(self.normal, "normal", nonzero=True), "normal")
        s = check_vector(self.axis_s, "axis_s", nonzero=True)
        self.axis_s = unit(s - (s @ self.normal) * self.normal, "axis_s")
        self.axis_t = np.cross(self.normal, self.axis_s)
        #: Plane offset: the mirror plane is ``normal . X = d_mm``.
        self.d_mm = float(self.normal @ self.centre_mm)
        #: Reflection matrix of the mirror plane in the world frame, eq. (2). The mirror is
        #: fixed during surgery (paper Section 2.1): make a new AuxMirror to move it.
        self.w_D = reflection_matrix(self.normal, self.d_mm)

    def intersect(self, origins_mm: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray parameters (N,) where rays meet the reflecting face, and a mask (N,) of hits
        inside the aperture from the front side."""
        o = np.atleast_2d(origins_mm)
        d = np.atleast_2d(dirs)
        denom = d @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.d_mm - o @ self.normal) / denom
        P = o + np.nan_to_num(t)[:, None] * d
        rel = P - self.centre_mm
        inside = (np.abs(rel @ self.axis_s) <= self.half_size_mm[0]) & (
            np.abs(rel @ self.axis_t) <= self.half_size_mm[1]
        )
        front = (o @ self.normal - self.d_mm) > 0
        ok = (denom < 0) & (t > 1e-9) & inside & front
        return t, ok

    def corners_mm(self) -> np.ndarray:
        """(4, 3) aperture corners, for display."""
        hs, ht = self.half_size_mm
        signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
        return self.centre_mm + signs[:, :1] * hs * self.axis_s + signs[:, 1:] * ht * self.axis_t


@dataclass(frozen=True)
class LaserSource:
    """Aiming laser: where it is, where it points, and its Gaussian beam profile.

    The 1/e^2 beam radius along the optical path length ``L`` is
    ``w(L) = waist_mm * sqrt(1 + ((L - waist_path_mm) / rayleigh_mm)^2)``.
    """

    position_mm: tuple[float, float, float]
    direction: tuple[float, float, float]
    waist_mm: float = 0.10
    waist_path_mm: float = 30.0
    rayleigh_mm: float = 15.0

    def radius_mm(self, path_mm: float) -> float:
        defocus = (path_mm - self.waist_path_mm) / self.rayleigh_mm
        return self.waist_mm * float(np.hypot(1.0, defocus))


@dataclass(frozen=True)
class BeamTrace:
    """Result of tracing the beam source -> steering mirror -> auxiliary mirror -> tissue.

    ``points_mm`` lists the polyline vertices actually travelled (the last one is the spot on
    a hit, or a point 60 mm along the beam after a miss). ``virtual_spot_mm`` is ``D X`` (eq.
    1), which lies on the straight continuation of the beam behind the auxiliary mirror.
    """

    outcome: BeamOutcome
    m_z: np.ndarray
    points_mm: np.ndarray
    spot_mm: np.ndarray | None = None
    virtual_spot_mm: np.ndarray | None = None
    incidence_rad: float | None = None
    path_mm: float | None = None
    spot_radius_mm: float | None = None


@dataclass(frozen=True)
class SpotView:
    """How one camera sees the spot: pixel position, visibility and image footprint."""

    camera: str
    visibility: Visibility
    uv_px: np.ndarray | None = None
    cov_px2: np.ndarray | None = None
    depth_mm: float | None = None

    @property
    def visible(self) -> bool:
        return self.visibility == "visible"


@dataclass
class Rig:
    """The whole bench; all poses in the world frame ``w``."""

    cameras: dict[str, Camera]
    steering: TipTiltGeometry
    aux: AuxMirror
    tissue: Surface
    laser: LaserSource
    _miss_length_mm: float = field(default=60.0, repr=False)

    # -- frames ----------------------------------------------------------------------------
    @property
    def w_T_m(self) -> np.ndarray:
        """Pose of the steering-mirror frame ``m`` (origin at the pivot, z along rest beam)."""
        return pose_from_rotation_translation(self.steering.w_R_m, self.steering.pivot_mm)

    def c_T_m(self, camera: str) -> np.ndarray:
        """Pose of the mirror frame in a camera frame (``c_T_m`` of eq. 17)."""
        return self.cameras[camera].c_T_w @ self.w_T_m

    def c_R_m(self, camera: str) -> np.ndarray:
        return self.c_T_m(camera)[:3, :3]

    # -- beam ------------------------------------------------------------------------------
    def trace_beam(self, m_z: np.ndarray) -> BeamTrace:
        """Trace the beam leaving the steering mirror along ``m_z`` (mirror frame)."""
        m_z = unit(check_vector(m_z, "m_z", nonzero=True), "m_z")
        w_dir = self.steering.w_R_m @ m_z
        pivot = self.steering.pivot_mm
        source = np.asarray(self.laser.position_mm, float)
        t_aux, ok = self.aux.intersect(pivot, w_dir)
        if not ok[0]:
            end = pivot + self._miss_length_mm * w_dir
            return BeamTrace("missed_aux_mirror", m_z, np.array([source, pivot, end]))
        P = pivot + t_aux[0] * w_dir
        w_dir2 = w_dir - 2.0 * (w_dir @ self.aux.normal) * self.aux.normal
        t_tis = self.tissue.intersect(P, w_dir2)[0]
        if not np.isfinite(t_tis):
            end = P + self._miss_length_mm * w_dir2
            return BeamTrace("missed_tissue", m_z, np.array([source, pivot, P, end]))
        X = P + t_tis * w_dir2
        normal = self.tissue.normal_at(X)[0]
        incidence = float(np.arccos(np.clip(-w_dir2 @ normal, -1.0, 1.0)))
        path = float(np.linalg.norm(pivot - source) + t_aux[0] + t_tis)
        return BeamTrace(
            "hit",
            m_z,
            np.array([source, pivot, P, X]),
            spot_mm=X,
            virtual_spot_mm=transform_points(self.aux.w_D, X),
            incidence_rad=incidence,
            path_mm=path,
            spot_radius_mm=self.laser.radius_mm(path),
        )

    # -- cameras ---------------------------------------------------------------------------
    def observe(self, camera: str, trace: BeamTrace) -> SpotView:
        """How ``camera`` sees the spot of ``trace`` through the auxiliary mirror.

        The camera sees the virtual spot ``X_R = D X`` (eq. 15); it is visible when the line of
        sight to ``X_R`` crosses the mirror inside its aperture, lands in the image, and the lit
        side of the tissue faces the camera's virtual position.
        """
        cam = self.cameras[camera]
        if trace.outcome != "hit":
            return SpotView(camera, "no_spot")
        X_R = trace.virtual_spot_mm
        c = cam.centre_mm
        R_cw = cam.c_T_w[:3, :3]
        c_X = R_cw @ X_R + cam.c_T_w[:3, 3]
        if c_X[2] <= 0:
            return SpotView(camera, "behind_camera")
        p = cam.K @ c_X
        uv = p[:2] / p[2]
        # The reflected line of sight must leave the tissue from its lit side.
        virtual_cam = self.aux.w_D[:3, :3] @ c + self.aux.w_D[:3, 3]
        if (virtual_cam - trace.spot_mm) @ self.tissue.normal_at(trace.spot_mm)[0] <= 0:
            return SpotView(camera, "back_facing", uv_px=uv)
        # Line of sight camera -> X_R must cross the mirror plane inside the aperture.
        n = self.aux.normal
        ray = X_R - c
        denom = ray @ n
        t_mirror = (self.aux.d_mm - c @ n) / denom if denom < 0 else np.inf
        rel = c + t_mirror * ray - self.aux.centre_mm if np.isfinite(t_mirror) else None
        if (rel is None or not 0 < t_mirror < 1.0
                or abs(rel @ self.aux.axis_s) > self.aux.half_size_mm[0]
                or abs(rel @ self.aux.axis_t) > self.aux.half_size_mm[1]):
            return SpotView(camera, "outside_aperture", uv_px=uv)
        if not cam.in_image(uv)[0]:
            return SpotView(camera, "outside_image", uv_px=uv)
        cov = self._spot_covariance(cam, trace, c_X)
        return SpotView(camera, "visible", uv_px=uv, cov_px2=cov, depth_mm=float(c_X[2]))

    def _spot_covariance(self, cam: Camera, trace: BeamTrace, c_X: np.ndarray) -> np.ndarray:
        """Image covariance (2, 2) in px^2 of the spot's Gaussian intensity footprint.

        The beam's circular cross-section of 1/e^2 radius w (sigma = w/2) lands on the tissue
        stretched by 1/cos(incidence) along the plane of incidence; the footprint is mapped to
        the image through the Jacobian of (tissue tangent plane -> D -> camera -> pixels).
        """
        X = trace.spot_mm
        n = self.tissue.normal_at(X)[0]
        beam = unit(X - trace.points_mm[-2], "beam")
        a = beam - (beam @ n) * n
        a = unit(a, "a") if a @ a > 1e-18 else unit(np.cross(n, [1.0, 0, 0]), "a")
        b = np.cross(n, a)
        sigma = 0.5 * trace.spot_radius_mm
        stretch = 1.0 / max(np.cos(trace.incidence_rad), 0.2)
        x, y, z = c_X
        K = cam.K
        J_proj = np.array([[K[0, 0] / z, K[0, 1] / z, -(K[0, 0] * x + K[0, 1] * y) / z**2],
                           [0.0, K[1, 1] / z, -K[1, 1] * y / z**2]])
        J = J_proj @ cam.c_T_w[:3, :3] @ self.aux.w_D[:3, :3] @ np.column_stack([a, b])
        S = np.diag([(sigma * stretch) ** 2, sigma**2])
        return J @ S @ J.T + (cam.defocus_px**2) * np.eye(2)

    def spot_views(self, m_z: np.ndarray) -> tuple[BeamTrace, dict[str, SpotView]]:
        trace = self.trace_beam(m_z)
        return trace, {name: self.observe(name, trace) for name in self.cameras}

    # -- virtual scene (eqs. 15-18) ----------------------------------------------------------
    def virtual_tissue_vertices(self, n: int = 21) -> tuple[np.ndarray, np.ndarray]:
        """Tissue mesh reflected behind the auxiliary mirror, ``X_R = D X``: (V, 3), (F, 3)."""
        verts, faces = self.tissue.sample_grid(n)
        return transform_points(self.aux.w_D, verts), faces[:, ::-1]

    def virtual_spot(self, m_z: np.ndarray, depth_mm: float) -> np.ndarray:
        """Point on the straight virtual beam at ``depth_mm`` from the pivot (eq. 18):
        ``m_X_R = depth * m_z``, returned in the world frame."""
        return transform_points(self.w_T_m, depth_mm * unit(m_z, "m_z"))


def table2_rig(
    *,
    surface: Literal["plane", "sphere"] = "plane",
    camera_separation_mm: float = 5.0,
    aux_offset_mm: float = 25.0,
    aux_angle_deg: float = -45.0,
    fold_offset_mm: float = 28.0,
    fold_angle_deg: float = 30.0,
    focal_px: float = 1100.0,
    pivot_drop_mm: float = 2.5,
    right_defocus_px: float = 1.2,
) -> Rig:
    """The simulated bench of the paper's Table II (Section 4, Fig. 7).

    The auxiliary mirror is centred ``aux_offset_mm`` ahead of the camera baseline, turned by
    ``aux_angle_deg`` about ``w_y``; it folds the forward line of sight towards ``+w_x``. The
    vocal fold is centred ``fold_offset_mm`` from the auxiliary mirror along the folded axis
    and turned by ``fold_angle_deg`` about ``w_y``. Cameras and beam aim at the centre of the
    virtual (reflected) fold.
    """
    aux_centre = np.array([0.0, 0.0, aux_offset_mm])
    aux_normal = rotation_about_axis(np.array([0.0, 1.0, 0.0]), np.radians(aux_angle_deg)) @ [
        0.0, 0.0, -1.0]
    aux = AuxMirror(aux_centre, aux_normal, axis_s=np.array([1.0, 0.0, 0.0]))
    folded = np.array([0.0, 0.0, 1.0]) - 2.0 * (aux.normal[2]) * aux.normal
    fold_centre = aux_centre + fold_offset_mm * folded
    fold_normal = rotation_about_axis(np.array([0.0, 1.0, 0.0]), np.radians(fold_angle_deg)) @ (
        -folded)
    axis_s = np.cross([0.0, 1.0, 0.0], fold_normal)
    if surface == "plane":
        tissue: Surface = PlanarPatch(fold_centre, fold_normal, axis_s, half_size_mm=(14.0, 12.0))
    elif surface == "sphere":
        tissue = SphericalCap(fold_centre, fold_normal, axis_s, half_size_mm=(14.0, 12.0),
                              radius_mm=25.0)
    else:
        raise ValueError(f"surface must be 'plane' or 'sphere', got {surface!r}")
    aim = transform_points(aux.w_D, fold_centre)  # centre of the virtual fold
    K = np.array([[focal_px, 0.0, 319.5], [0.0, focal_px, 239.5], [0.0, 0.0, 1.0]])
    cams = {}
    for name, x, defocus in (("left", -0.5, 0.0), ("right", 0.5, right_defocus_px)):
        c = np.array([x * camera_separation_mm, 0.0, 0.0])
        R = look_at_rotation(aim - c, np.array([0.0, 1.0, 0.0]))
        cams[name] = Camera(name, K, pose_from_rotation_translation(R, c), defocus_px=defocus)
    pivot = np.array([0.0, pivot_drop_mm, 0.0])
    source = pivot + np.array([0.0, 12.0, 0.0])  # laser fed from below, 45 deg fold mirror
    incoming = unit(pivot - source, "incoming")
    steering = TipTiltGeometry(pivot, incoming, unit(aim - pivot, "rest beam"))
    laser = LaserSource(tuple(source), tuple(incoming))
    return Rig(cams, steering, aux, tissue, laser)
