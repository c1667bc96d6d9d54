"""Live 3D view of the bench in viser: cameras, mirrors, tissue, beam and the virtual scene.

Scene units
-----------
viser's camera controls, near/far planes and lighting are tuned for scenes of a few metres,
so the bench (millimetres) is shown **in metres**: a point ``X_mm`` of the bench frame ``w``
is drawn at ``X_mm * SCALE`` with ``SCALE = 1e-3``, axes unchanged (``w_x`` left -> right
camera, ``w_y`` down, ``w_z`` forward). The scene's up direction is set to ``-y`` so that the
bench's "up" is up on screen. Click rays come back in the same scaled frame and are divided
by ``SCALE`` (see :func:`click_ray_to_tissue_point`).

Threading
---------
viser runs its own server thread and calls GUI/click callbacks from its thread pool;
:meth:`BenchView.update` is called from the console's publisher thread. One lock serialises
every handle update, and the ``on_target`` callback runs in viser's pool (never in the
caller's thread), so a slow consumer cannot stall the publisher.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import cv2
import numpy as np
import viser
import viser.transforms as vtf

from servo.geometry import reflect_directions, reflect_points
from servo.sim.rig import BeamTrace, Rig
from servo.sim.texture import tissue_texture

__all__ = ["SCALE", "BenchView", "click_ray_to_tissue_point"]

log = logging.getLogger(__name__)

SCALE = 1e-3
"""viser units (metres) per bench millimetre."""

_FRAME_SIZE = (160, 120)  # thumbnail (w, h) shown in the frustums: JPEG-encoding 640x480 at
# 10 Hz per camera would dominate the update budget and the websocket.
_STEERING_HALF_MM = 1.5  # 3 x 3 mm steering mirror
_FRUSTUM_DEPTH_MM = 7.0  # image plane this far in front of each camera
_SPOT_RADIUS_MM = 0.45  # drawn larger than the real ~0.1 mm spot so it can be seen
_TEXTURE_PX_PER_MM = 12.0
_TISSUE_GRID_N = 60

# Beam styles per laser state: (RGB colour, thickness in screen pixels).
_BEAM_STYLE: dict[str, tuple[tuple[int, int, int], float]] = {
    "standby": ((60, 150, 70), 1.5),  # dim green aiming beam
    "ready": ((40, 230, 70), 2.5),  # bright green aiming beam
    "emitting": ((255, 30, 30), 6.0),  # treatment beam: red and thick
}
_LASER_BADGE = {"standby": "standby (aiming beam dim)", "ready": "READY (aiming beam)",
                "emitting": "**EMITTING**"}
_VIRTUAL_COLOUR = (230, 60, 230)  # magenta: clearly not a physical beam
_SPOT_MARK_BGR = (0, 255, 255)  # yellow ring drawn on the thumbnails around detected spots
# viser renders on demand: each change sent makes the browser draw frames for ~250 ms. On a
# PC without a GPU (software WebGL) every frame costs the page's CPU, so only changes that
# can be seen are sent: the beam when the mirror turned by more than this,
_GEOMETRY_EPS_RAD = 2e-5  # (2e-5 rad: the spot moves ~2 um on the fold, far below a pixel)
# the spot read-out at most this often,
_TEXT_PERIOD_S = 0.5
# and the camera thumbnails when a spot moved by this much (at most max_frame_hz), else
# every _IDLE_FRAME_PERIOD_S so that the images stay live. (Each thumbnail sent makes the
# browser draw a quarter second of frames: refreshed every 2 s, an idle view cost the GPU
# process of a browser without a GPU 0.28-0.33 core; every 10 s, about 0.2.)
_THUMB_MOVE_PX = 1.0
_IDLE_FRAME_PERIOD_S = 10.0


def click_ray_to_tissue_point(
    rig: Rig,
    origin: np.ndarray,
    direction: np.ndarray,
    scale: float = SCALE,
    *,
    virtual: bool = False,
) -> np.ndarray | None:
    """Point of the tissue (world mm) picked by a click ray of the 3D view.

    Parameters
    ----------
    rig : the bench.
    origin, direction : (3,) click ray in viser world coordinates (scene units).
    scale : scene units per millimetre (``SCALE`` for :class:`BenchView`).
    virtual : the ray picked the *virtual* tissue (eqs. 15-18); it is reflected through the
        auxiliary mirror first, so the returned point is the real tissue point ``X`` whose
        image ``D X`` was clicked.

    Returns
    -------
    (3,) point on the tissue in the world frame (mm), or None when the ray misses it (or
    hits it from behind).
    """
    o = np.asarray(origin, dtype=float).reshape(3) / scale
    d = np.asarray(direction, dtype=float).reshape(3)
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))) or np.linalg.norm(d) == 0:
        return None
    if virtual:
        # D is an involution: the reflected ray meets the real tissue where the clicked
        # ray meets its mirror image.
        o = reflect_points(rig.aux.w_D, o[None])[0]
        d = reflect_directions(rig.aux.w_D, d[None])[0]
    t = rig.tissue.intersect(o[None], d[None])[0]
    if not np.isfinite(t):
        return None
    return o + t * d


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    return vtf.SO3.from_matrix(R).wxyz


def _rotation_with_z(z: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """Rotation whose third column is ``z`` and whose first column follows ``x_hint``."""
    z = z / np.linalg.norm(z)
    x = x_hint - (x_hint @ z) * z
    if np.linalg.norm(x) < 1e-9:  # hint parallel to z: any perpendicular will do
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x = x / np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _polyline_segments(points: np.ndarray) -> np.ndarray:
    """(N, 3) polyline -> (N-1, 2, 3) segments for ``add_line_segments``."""
    p = np.asarray(points, dtype=float)
    return np.stack([p[:-1], p[1:]], axis=1)


def _dashes(a: np.ndarray, b: np.ndarray, n: int = 24, duty: float = 0.55) -> np.ndarray:
    """``n`` dashes (n, 2, 3) from ``a`` to ``b``: a fixed count keeps the handle's array
    shape, so updates stay in place."""
    f = np.arange(n) / n
    starts = a + f[:, None] * (b - a)
    ends = a + (f + duty / n)[:, None] * (b - a)
    return np.stack([starts, ends], axis=1)


def _spot_uv(value: Any) -> np.ndarray | None:
    """Pixel (2,) from whatever the console passes for a camera's spot: None, a sequence
    ``(u, v)``, an object with ``uv_px`` (e.g. :class:`servo.sim.rig.SpotView`), or a mapping
    with ``"uv_px"``/``"uv"``."""
    if value is None:
        return None
    if isinstance(value, Mapping):
        value = value.get("uv_px", value.get("uv"))
    elif hasattr(value, "uv_px"):
        if getattr(value, "visible", True) is False:
            return None
        value = value.uv_px
    if value is None:
        return None
    uv = np.asarray(value, dtype=float).reshape(-1)
    if uv.size != 2 or not np.all(np.isfinite(uv)):
        return None
    return uv


def _thumbnail(frame_bgr: np.ndarray, size: tuple[int, int], uv_px: np.ndarray | None,
               full_size: tuple[int, int]) -> np.ndarray:
    """Downscaled RGB copy of a BGR frame, with a ring around the detected spot."""
    img = frame_bgr
    # Halving with INTER_LINEAR averages exact 2x2 blocks: as clean as INTER_AREA for the
    # usual 640 -> 160 and about twice as fast.
    while img.shape[1] >= 2 * size[0] and img.shape[0] >= 2 * size[1]:
        img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2),
                         interpolation=cv2.INTER_LINEAR)
    if (img.shape[1], img.shape[0]) != size:
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    if uv_px is not None:
        sx, sy = size[0] / full_size[0], size[1] / full_size[1]
        centre = (int(round((uv_px[0] + 0.5) * sx - 0.5)), int(round((uv_px[1] + 0.5) * sy - 0.5)))
        cv2.circle(img, centre, 5, _SPOT_MARK_BGR, 1, cv2.LINE_AA)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _tissue_uv(rig: Rig, verts_mm: np.ndarray) -> np.ndarray:
    """Texture coordinates (V, 2) in trimesh's convention (v up; flipped on GLB export) that
    reproduce :func:`servo.sim.render.render_background`'s mapping of ``tissue_texture``."""
    hs, ht = rig.tissue.half_size_mm
    st = rig.tissue.texture_coords(verts_mm)
    return np.column_stack([(st[:, 0] + hs) / (2 * hs), 1.0 - (st[:, 1] + ht) / (2 * ht)])


class BenchView:
    """viser server showing the bench at true scale, updated live by the console.

    Parameters
    ----------
    rig : the bench geometry (fixed for the life of the view).
    host, port : where viser listens; ``port=0`` picks a free port (see :attr:`port`).
    on_target : called with a (3,) tissue point in world mm when the user clicks the tissue
        (or its virtual image) in 3D. Runs in viser's thread pool.
    max_frame_hz : camera thumbnails are re-sent at most this often (while a spot moves;
        every 2 s when nothing moves).
    """

    def __init__(
        self,
        rig: Rig,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        on_target: Callable[[np.ndarray], None] | None = None,
        max_frame_hz: float = 5.0,
    ) -> None:
        self.rig = rig
        self.on_target = on_target
        self._lock = threading.RLock()
        self._closed = False
        self._frame_period_s = 1.0 / max_frame_hz if max_frame_hz > 0 else 0.0
        self._last_frame_s = -math.inf
        self._frame_spots: dict[str, np.ndarray | None] = {}  # spots on the shown thumbnails
        self._last_text_s = -math.inf
        self.sent = {"geometry": 0, "text": 0, "frames": 0}  # changes sent (tests, bench)
        self._laser = ""
        self._warned_states: set[str] = set()
        self._angles: np.ndarray | None = None
        self._trace: BeamTrace | None = None
        self._beam_text = ""
        self._spot_text = ""
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        try:
            with self.server.atomic():
                self._build_scene()
                self._build_gui()
                self._set_initial_camera()
            self.update(mirror_rad=np.zeros(2))
        except BaseException:
            self.server.stop()
            raise

    # -- construction -------------------------------------------------------------------
    def _build_scene(self) -> None:
        rig, scene = self.rig, self.server.scene
        scene.set_up_direction("-y")  # bench w_y points down
        # No shadow maps (viser's default lights cast them: a depth pass per light and
        # frame), and no environment map: on a PC without a GPU the browser draws the
        # view's WebGL frames on the CPU the page needs. Its GPU process took 0.38 core with
        # shadows, 0.30 without, 0.12 for the page alone (idle console). The environment
        # map (an HDR image prefiltered by the client, PMREM, and the physical shaders'
        # compilation, all in software) held the GPU process at 1.2-1.5 cores for ~10 s
        # after the view connected: the image panes at 21-24 fps, with a second below 4.
        # Lit by ambient and hemisphere lights instead (the textured tissue looks the
        # same): 26-28 fps, never below 14 in a second (2026-12-21, two rounds each).
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        scene.configure_environment_map(None)
        scene.add_light_ambient("/lights/ambient", intensity=0.6)
        scene.add_light_hemisphere("/lights/hemisphere", sky_color=(255, 255, 255),
                                   ground_color=(120, 110, 110), intensity=1.2)
        scene.add_frame("/world", axes_length=5 * SCALE, axes_radius=0.15 * SCALE,
                        origin_radius=0.3 * SCALE)
        self.frustums: dict[str, viser.CameraFrustumHandle] = {}
        for name, cam in rig.cameras.items():
            R, t = cam.w_T_c[:3, :3], cam.w_T_c[:3, 3]
            fov = 2.0 * math.atan(0.5 * cam.height_px / cam.K[1, 1])
            aspect = cam.width_px / cam.height_px
            # viser normalises the frustum to unit volume before applying `scale`; undo that
            # so the image plane sits at a known depth.
            depth_per_scale = (math.tan(0.5 * fov) ** 2 * aspect / 3.0) ** (-1.0 / 3.0)
            # Frustums follow OpenCV axes like the bench cameras, so w_T_c is used as is.
            self.frustums[name] = scene.add_camera_frustum(
                f"/cameras/{name}", fov=fov, aspect=aspect,
                scale=_FRUSTUM_DEPTH_MM / depth_per_scale * SCALE,
                thickness=1.5, thickness_units="screen",
                color=(40, 40, 40), wxyz=_quat_from_matrix(R), position=t * SCALE,
            )
            scene.add_label(f"/cameras/{name}/label", name, position=(0.0, -2 * SCALE, 0.0),
                            anchor="bottom-center")

        # Steering mirror: a square in its own xy plane, turned so its z is the live normal.
        h = _STEERING_HALF_MM * SCALE
        square = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        quad = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
        self.steering_mirror = scene.add_mesh_simple(
            "/steering_mirror", square, quad, color=(205, 205, 215), side="double",
            position=rig.steering.pivot_mm * SCALE, material="standard",
        )
        scene.add_label("/steering_mirror_label", "steering mirror",
                        position=(rig.steering.pivot_mm + [0.0, 3.0, 0.0]) * SCALE)

        self.aux_mirror = scene.add_mesh_simple(
            "/aux_mirror", rig.aux.corners_mm() * SCALE, quad, color=(150, 190, 230),
            opacity=0.35, side="double", cast_shadow=False, receive_shadow=False,
        )
        top = rig.aux.corners_mm()[np.argmin(rig.aux.corners_mm()[:, 1])]
        scene.add_label("/aux_mirror_label", "aux mirror", position=top * SCALE)

        src = np.asarray(rig.laser.position_mm, dtype=float)
        scene.add_icosphere("/laser_source", radius=0.6 * SCALE, color=(90, 90, 90),
                            position=src * SCALE)
        self.laser_label = scene.add_label("/laser_label", "laser", anchor="top-center",
                                           position=(src + [0.0, 1.0, 0.0]) * SCALE)

        verts, faces = rig.tissue.sample_grid(_TISSUE_GRID_N)
        vverts, vfaces = rig.virtual_tissue_vertices(_TISSUE_GRID_N)
        uv = _tissue_uv(rig, verts)  # the virtual vertex i is D applied to vertex i
        self.textured = False
        try:
            texture = self._texture_image()
            self.tissue = self._add_textured(scene, "/tissue", verts, faces, uv, texture, None)
            self.virtual_tissue = self._add_textured(
                scene, "/virtual/tissue", vverts, vfaces, uv, texture, (205, 215, 255, 255))
            self.textured = True
        except ImportError:
            log.warning("trimesh/Pillow not available: tissue drawn in plain pink")
            self.tissue = scene.add_mesh_simple("/tissue", verts * SCALE, faces,
                                                color=(225, 150, 160), side="double")
            self.virtual_tissue = scene.add_mesh_simple(
                "/virtual/tissue", vverts * SCALE, vfaces, color=(200, 150, 215),
                side="double", opacity=0.8)
        scene.add_label("/tissue_label", "tissue", anchor="bottom-center",
                        position=verts[np.argmin(verts[:, 1])] * SCALE)
        self.tissue.on_click(self._on_tissue_click)
        self.virtual_tissue.on_click(self._on_virtual_tissue_click)

        pts = np.zeros((3, 2, 3))
        self.beam = scene.add_line_segments("/beam", pts, _BEAM_STYLE["standby"][0],
                                            thickness=_BEAM_STYLE["standby"][1],
                                            thickness_units="screen")
        self.spot = scene.add_icosphere("/spot", radius=_SPOT_RADIUS_MM * SCALE,
                                        color=_BEAM_STYLE["standby"][0], visible=False,
                                        cast_shadow=False)
        self.virtual_beam = scene.add_line_segments(
            "/virtual/beam", _dashes(np.zeros(3), np.ones(3)), _VIRTUAL_COLOUR,
            thickness=2.0, thickness_units="screen")
        self.virtual_spot = scene.add_icosphere(
            "/virtual/spot", radius=_SPOT_RADIUS_MM * SCALE, color=_VIRTUAL_COLOUR,
            cast_shadow=False)
        self.virtual_label = scene.add_label(
            "/virtual/label", "virtual tissue  X_R = D X", anchor="bottom-center",
            position=(vverts[np.argmin(vverts[:, 1])]) * SCALE)

    def _texture_image(self) -> np.ndarray:
        hs, ht = self.rig.tissue.half_size_mm
        bgr = tissue_texture((2 * hs, 2 * ht), px_per_mm=_TEXTURE_PX_PER_MM)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    @staticmethod
    def _add_textured(scene: viser.SceneApi, name: str, verts_mm: np.ndarray,
                      faces: np.ndarray, uv: np.ndarray, rgb: np.ndarray,
                      tint: tuple[int, int, int, int] | None) -> viser.GlbHandle:
        """Textured mesh through trimesh (a dependency of viser itself); ImportError when
        trimesh or Pillow is missing."""
        import trimesh
        from PIL import Image

        material = trimesh.visual.material.PBRMaterial(
            baseColorTexture=Image.fromarray(rgb), baseColorFactor=tint,
            metallicFactor=0.0, roughnessFactor=0.85, doubleSided=True)
        mesh = trimesh.Trimesh(
            vertices=verts_mm * SCALE, faces=faces, process=False,
            visual=trimesh.visual.TextureVisuals(uv=uv, material=material))
        return scene.add_mesh_trimesh(name, mesh)

    def _build_gui(self) -> None:
        gui = self.server.gui
        self.laser_md = gui.add_markdown("**Laser:** —")
        self.virtual_checkbox = gui.add_checkbox(
            "Virtual scene (eqs. 15-18)", initial_value=False,
            hint="Tissue reflected behind the auxiliary mirror (X_R = D X) and the straight "
                 "virtual beam from the steering-mirror pivot.")
        self.virtual_checkbox.on_update(lambda _event: self._apply_virtual_visibility())
        self.beam_md = gui.add_markdown("")
        gui.add_markdown("*Click the tissue (or its virtual image) to set a target.*")

    def _set_initial_camera(self) -> None:
        rig = self.rig
        pts = np.vstack([
            *(c.centre_mm for c in rig.cameras.values()),
            rig.aux.corners_mm(),
            rig.tissue.sample_grid(3)[0],
            rig.virtual_tissue_vertices(3)[0],
            np.asarray(rig.laser.position_mm, dtype=float),
        ])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre = 0.5 * (lo + hi)
        extent = float(np.linalg.norm(hi - lo))
        # From above (-y is up) and a little behind the endoscope tip: the beam folds in the
        # x-z plane, so that is the plane to look onto.
        view_dir = np.array([-0.25, -0.85, -0.45])
        cam = self.server.initial_camera
        cam.look_at = centre * SCALE
        cam.position = (centre + 0.85 * extent * view_dir / np.linalg.norm(view_dir)) * SCALE
        cam.up = (0.0, -1.0, 0.0)
        cam.near = 0.5 * SCALE
        cam.far = 100.0 * extent * SCALE

    # -- public API ---------------------------------------------------------------------
    @property
    def port(self) -> int:
        """Port viser actually listens on."""
        return int(self.server.get_port())

    @property
    def virtual_visible(self) -> bool:
        """Whether the "Virtual scene" checkbox is ticked."""
        return bool(self.virtual_checkbox.value)

    @property
    def trace(self) -> BeamTrace | None:
        """Beam trace shown by the last :meth:`update`."""
        return self._trace

    def update(
        self,
        *,
        mirror_rad: np.ndarray,
        frames: dict[str, np.ndarray] | Callable[[], dict[str, np.ndarray]] | None = None,
        laser: str = "standby",
        spots: dict | None = None,
    ) -> None:
        """Refresh the live parts of the scene.

        Parameters
        ----------
        mirror_rad : (2,) steering-mirror angles (tip, tilt) in rad.
        frames : BGR uint8 images per camera name, or a function returning them (called
            only when thumbnails are due); thumbnails are re-sent at most ``max_frame_hz``.
        laser : "standby", "ready" or "emitting" (other strings are shown as text with the
            standby beam style).
        spots : detected spot per camera (``(u, v)`` pixels, a ``SpotView``, a mapping with
            ``"uv_px"``, or None); marked on the thumbnails and listed in the panel.
        """
        q = np.asarray(mirror_rad, dtype=float).reshape(2)
        if not np.all(np.isfinite(q)):
            raise ValueError(f"mirror_rad must be two finite angles, got {mirror_rad!r}")
        with self._lock:
            if self._closed:
                return
            now = time.monotonic()
            with self.server.atomic():
                if self._angles is None or np.max(np.abs(q - self._angles)) > _GEOMETRY_EPS_RAD:
                    self._update_geometry(q)
                    self.sent["geometry"] += 1
                if laser != self._laser:
                    self._update_laser(laser)
                self._update_spot_text(spots)
                self._refresh_status(now)
                if frames and self._frames_due(now, spots or {}):
                    if callable(frames):  # fetched only when thumbnails are due
                        frames = frames()
                    self._last_frame_s = now
                    self._frame_spots = {c: _spot_uv((spots or {}).get(c)) for c in frames}
                    self._update_frames(frames, spots or {})
                    self.sent["frames"] += 1

    def _frames_due(self, now: float, spots: dict) -> bool:
        """New thumbnails: the first ones, then when a detected spot moved (or appeared or
        vanished), at most ``max_frame_hz``; without motion every ``_IDLE_FRAME_PERIOD_S``."""
        since = now - self._last_frame_s
        if since >= _IDLE_FRAME_PERIOD_S:
            return True
        if since < self._frame_period_s:
            return False
        for c, shown in self._frame_spots.items():
            uv = _spot_uv(spots.get(c))
            if (uv is None) != (shown is None):
                return True
            if uv is not None and np.hypot(*(uv - shown)) > _THUMB_MOVE_PX:
                return True
        return False

    def close(self) -> None:
        """Stop the server and release the port; safe to call more than once."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self.server.stop()

    def __enter__(self) -> BenchView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- updates (called with the lock held) ----------------------------------------------
    def _update_geometry(self, q: np.ndarray) -> None:
        rig = self.rig
        self._angles = q.copy()
        R = _rotation_with_z(rig.steering.w_normal(q), rig.steering.w_axis_tip)
        self.steering_mirror.wxyz = _quat_from_matrix(R)
        trace = rig.trace_beam(rig.steering.beam_direction(q))
        self._trace = trace
        self.beam.points = _polyline_segments(trace.points_mm * SCALE)
        if trace.spot_mm is not None:
            self.spot.position = trace.spot_mm * SCALE
        self.spot.visible = trace.spot_mm is not None
        if trace.virtual_spot_mm is not None:
            self.virtual_beam.points = _dashes(rig.steering.pivot_mm * SCALE,
                                               trace.virtual_spot_mm * SCALE)
            self.virtual_spot.position = trace.virtual_spot_mm * SCALE
        self._apply_virtual_visibility()
        outcome = {"hit": "on tissue", "missed_aux_mirror": "misses the aux mirror",
                   "missed_tissue": "misses the tissue"}[trace.outcome]
        text = (f"**Beam:** {outcome}  \n"
                f"tip {np.degrees(q[0]):+.3f}°, tilt {np.degrees(q[1]):+.3f}°")
        if trace.spot_mm is not None:
            x, y, z = trace.spot_mm
            text += f"  \nspot ({x:.2f}, {y:.2f}, {z:.2f}) mm"
        self._beam_text = text

    def _update_laser(self, laser: str) -> None:
        self._laser = laser
        if laser not in _BEAM_STYLE and laser not in self._warned_states:
            self._warned_states.add(laser)
            log.warning("unknown laser state %r: shown with the standby style", laser)
        colour, thickness = _BEAM_STYLE.get(laser, _BEAM_STYLE["standby"])
        self.beam.colors = np.array(colour, dtype=np.uint8)
        self.beam.thickness = thickness
        self.spot.color = colour
        badge = _LASER_BADGE.get(laser, laser.upper())
        self.laser_md.content = f"**Laser:** {badge}"
        self.laser_label.text = f"laser: {laser}"

    def _update_spot_text(self, spots: dict | None) -> None:
        text = ""
        if spots:
            parts = []
            for name in self.rig.cameras:
                uv = _spot_uv(spots.get(name))
                parts.append(f"{name} ({uv[0]:.1f}, {uv[1]:.1f}) px" if uv is not None
                             else f"{name} —")
            text = "  \n**Detected:** " + ", ".join(parts)
        self._spot_text = text

    def _refresh_status(self, now: float) -> None:
        content = self._beam_text + self._spot_text
        if content == self.beam_md.content:  # the setter re-parses the markdown every time
            return
        # Noise moves the spot read-out by hundredths of a pixel every frame: that part at
        # most 2 Hz; a change of the beam's text (the mirror turned) at once.
        beam_changed = not self.beam_md.content.startswith(self._beam_text)
        if beam_changed or now - self._last_text_s >= _TEXT_PERIOD_S:
            self._last_text_s = now
            self.beam_md.content = content
            self.sent["text"] += 1

    def _update_frames(self, frames: dict[str, np.ndarray], spots: dict) -> None:
        for name, frame in frames.items():
            handle = self.frustums.get(name)
            if handle is None or frame is None:
                continue
            cam = self.rig.cameras[name]
            uv = _spot_uv(spots.get(name))
            handle.image = _thumbnail(frame, _FRAME_SIZE, uv, (cam.width_px, cam.height_px))

    def _apply_virtual_visibility(self) -> None:
        with self._lock:
            if self._closed:
                return
            show = bool(self.virtual_checkbox.value)
            has_spot = self._trace is not None and self._trace.virtual_spot_mm is not None
            self.virtual_tissue.visible = show
            self.virtual_label.visible = show
            self.virtual_beam.visible = show and has_spot
            self.virtual_spot.visible = show and has_spot

    # -- clicks (viser's thread pool) -------------------------------------------------------
    def _on_tissue_click(self, event: viser.SceneNodePointerEvent) -> None:
        self._pick(event, virtual=False)

    def _on_virtual_tissue_click(self, event: viser.SceneNodePointerEvent) -> None:
        self._pick(event, virtual=True)

    def _pick(self, event: viser.SceneNodePointerEvent, *, virtual: bool) -> None:
        X = click_ray_to_tissue_point(self.rig, np.asarray(event.ray_origin),
                                      np.asarray(event.ray_direction), SCALE, virtual=virtual)
        if X is None:
            log.info("click ray missed the tissue (virtual=%s)", virtual)
            return
        if self.on_target is None:
            return
        try:
            self.on_target(X)
        except Exception:
            # viser's pool would only print it; log with context and keep the view alive.
            log.exception("on_target(%s) failed", X)
