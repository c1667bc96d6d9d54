"""Synthetic camera images of the bench, seen through the auxiliary mirror.

Everything static (tissue texture through the mirror, shading, vignetting, the mirror's
aperture, specular highlights) is ray traced once per camera into an OpenCV remap; a frame is
then a copy of a pre-noised background plus the laser spot drawn in a small window with
fresh noise. That keeps a stereo frame pair well under a millisecond.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import cv2
import numpy as np

from .rig import Camera, Rig, SpotView
from .texture import tissue_texture

__all__ = ["CameraRenderer", "RenderConfig", "render_background"]

_APERTURE_LEVEL = 6  # black: outside the auxiliary mirror (endoscope housing)
_DEEP_LEVEL = (18, 14, 34)  # dark red: through the mirror, but beyond the tissue patch


@dataclass(frozen=True)
class RenderConfig:
    """Image formation parameters.

    ``noise_sigma`` is the sensor noise in grey levels; ``spot_peak`` the peak level the laser
    adds in the green channel for a spot of ``spot_ref_sigma_px`` (it falls as the spot
    spreads, so large spots are dimmer); ``specular`` adds static highlight streaks.
    """

    noise_sigma: float = 2.0
    spot_peak: float = 700.0
    spot_ref_sigma_px: float = 2.5
    spot_colour: tuple[float, float, float] = (0.30, 1.0, 0.35)  # B, G, R response to 532 nm
    specular: bool = False
    n_noise_frames: int = 8
    texture_px_per_mm: float = 25.0
    seed: int = 3


def _mirror_rays(rig: Rig, cam: Camera, u_px: np.ndarray, v_px: np.ndarray):
    """Lines of sight of pixels (u_px, v_px) (any equal shapes, flattened) folded by the
    auxiliary mirror's plane: (dirs, P, dirs2, t1, in_aperture), each (N, ...) in the world
    frame (``P`` on the mirror's plane, ``dirs2`` reflected)."""
    pix = np.stack([u_px.ravel(), v_px.ravel(), np.ones(u_px.size)], axis=1)
    dirs = pix @ np.linalg.inv(cam.K).T @ cam.w_T_c[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    c = cam.centre_mm
    t1, in_aperture = rig.aux.intersect(np.broadcast_to(c, dirs.shape), dirs)
    P = c + np.nan_to_num(t1)[:, None] * dirs
    n = rig.aux.normal
    dirs2 = dirs - 2.0 * (dirs @ n)[:, None] * n
    return dirs, P, dirs2, t1, in_aperture


def _shade(cam: Camera, dirs: np.ndarray, dirs2: np.ndarray, normals: np.ndarray,
           t1: np.ndarray, t2: np.ndarray) -> np.ndarray:
    """Illumination factor (N,). Light comes from the endoscope tip, beside the cameras,
    through the same mirror: Lambert term, inverse-square fall-off along the folded path,
    lens vignetting."""
    lambert = np.clip(-(dirs2 * normals).sum(axis=1), 0.0, 1.0)
    path = np.nan_to_num(t1) + np.nan_to_num(t2)
    falloff = (53.0 / np.maximum(path, 1.0)) ** 2
    cos_off = dirs @ cam.w_T_c[:3, 2]
    return np.clip(0.75 * (0.35 + 0.75 * lambert) * falloff * cos_off**4, 0.0, 1.25)


def _texture_for(rig: Rig, cfg: RenderConfig, texture: np.ndarray | None) -> np.ndarray:
    if texture is not None:
        return texture
    hs, ht = rig.tissue.half_size_mm
    return tissue_texture((2 * hs, 2 * ht), px_per_mm=cfg.texture_px_per_mm, seed=cfg.seed)


def _texture_maps(tissue, texture: np.ndarray, X_mm: np.ndarray, half_size_mm=None):
    """Texture pixel coordinates (map_x, map_y) (N,) float32 of tissue points (N, 3)."""
    st = tissue.texture_coords(X_mm)
    hs, ht = tissue.half_size_mm if half_size_mm is None else half_size_mm
    ppmm = texture.shape[1] / (2 * hs)
    return (((st[:, 0] + hs) * ppmm - 0.5).astype(np.float32),
            ((st[:, 1] + ht) * ppmm - 0.5).astype(np.float32))


def render_background(rig: Rig, cam: Camera, cfg: RenderConfig,
                      texture: np.ndarray | None = None) -> np.ndarray:
    """Noise-free BGR image (H, W, 3) of the tissue seen by ``cam`` through the mirror."""
    h, w = cam.height_px, cam.width_px
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    dirs, P, dirs2, t1, in_aperture = _mirror_rays(rig, cam, u, v)
    t2 = rig.tissue.intersect(P, dirs2)
    hit = in_aperture & np.isfinite(t2)
    X = P + np.nan_to_num(t2)[:, None] * dirs2
    tissue = rig.tissue
    texture = _texture_for(rig, cfg, texture)
    map_x, map_y = _texture_maps(tissue, texture, X)
    img = cv2.remap(texture, map_x.reshape(h, w), map_y.reshape(h, w), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REFLECT)
    normals = tissue.normal_at(np.where(hit[:, None], X, tissue.frame.centre_mm))
    shade = _shade(cam, dirs, dirs2, normals, t1, t2).reshape(h, w, 1).astype(np.float32)
    out = img.astype(np.float32) * shade
    out[~hit.reshape(h, w)] = _DEEP_LEVEL
    out[~in_aperture.reshape(h, w)] = _APERTURE_LEVEL
    if cfg.specular:
        _add_speculars(out, hit.reshape(h, w), np.random.default_rng(cfg.seed + 17))
    return np.clip(out, 0, 255).astype(np.uint8)


def _add_speculars(img: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> None:
    """Static wet-tissue highlights: elongated white streaks, blurred, often saturated."""
    layer = np.zeros(img.shape[:2], np.float32)
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return
    for _ in range(6):
        i = int(rng.integers(len(xs)))
        length = float(rng.uniform(8, 20))
        axes = (int(length), max(1, int(length / rng.uniform(3.5, 6.0))))
        cv2.ellipse(layer, (int(xs[i]), int(ys[i])), axes, float(rng.uniform(0, 180)), 0, 360,
                    float(rng.uniform(180, 320)), -1, cv2.LINE_AA)
    layer = cv2.GaussianBlur(layer, (0, 0), 1.5)
    img += layer[..., None]


class CameraRenderer:
    """Renders frames of one camera; build once per (rig, camera), then call :meth:`render`."""

    def __init__(self, rig: Rig, camera: str, config: RenderConfig | None = None,
                 *, texture: np.ndarray | None = None) -> None:
        self.cfg = config or RenderConfig()
        self.cam = rig.cameras[camera]
        self.background = render_background(rig, self.cam, self.cfg, texture)
        rng = self._init_noise(camera)
        bank = []
        for _ in range(self.cfg.n_noise_frames):
            noise = rng.normal(0.0, self.cfg.noise_sigma, self.background.shape)
            bank.append(np.clip(self.background + noise, 0, 255).astype(np.uint8))
        self._bank = bank
        self._init_spot_noise()

    def _init_noise(self, camera: str) -> np.random.Generator:
        """The camera's noise generator (seeded by its name), to draw the frames' noise
        from, then :meth:`_init_spot_noise`."""
        self._rng = np.random.default_rng(self.cfg.seed + zlib.crc32(camera.encode()) % 1000)
        self._k = 0
        self._colour = np.array(self.cfg.spot_colour, np.float32)
        return self._rng

    def _init_spot_noise(self) -> None:
        # Fresh-looking noise for the spot window without drawing normals every frame: a
        # pool much larger than a window, read at a random offset.
        self._noise_pool = self._rng.normal(0.0, self.cfg.noise_sigma, (256, 256, 3)).astype(
            np.float32)

    def render(self, view: SpotView | None, *, power: float = 1.0) -> np.ndarray:
        """BGR uint8 frame (H, W, 3) with the spot of ``view`` (if visible) drawn in."""
        self._k = (self._k + 1) % len(self._bank)
        frame = self._bank[self._k].copy()
        if view is not None and view.visible and power > 0:
            self._draw_spot(frame, view.uv_px, view.cov_px2, power)
        return frame

    def _draw_spot(self, frame: np.ndarray, uv: np.ndarray, cov: np.ndarray, power: float) -> None:
        sig_max = float(np.sqrt(np.linalg.eigvalsh(cov).max()))
        r = int(np.ceil(4.5 * sig_max)) + 1
        h, w = frame.shape[:2]
        u0, v0 = int(round(uv[0])), int(round(uv[1]))
        x0, x1 = max(u0 - r, 0), min(u0 + r + 1, w)
        y0, y1 = max(v0 - r, 0), min(v0 + r + 1, h)
        if x0 >= x1 or y0 >= y1:
            return
        xs = np.arange(x0, x1, dtype=np.float32) - np.float32(uv[0])
        ys = np.arange(y0, y1, dtype=np.float32) - np.float32(uv[1])
        dx, dy = np.meshgrid(xs, ys)
        icov = np.linalg.inv(cov).astype(np.float32)
        q = icov[0, 0] * dx * dx + 2 * icov[0, 1] * dx * dy + icov[1, 1] * dy * dy
        det_sig = float(np.sqrt(np.sqrt(np.linalg.det(cov))))
        peak = self.cfg.spot_peak * power * (self.cfg.spot_ref_sigma_px / det_sig) ** 2
        g = (peak * np.exp(-0.5 * q))[..., None] * self._colour
        patch = self.background[y0:y1, x0:x1].astype(np.float32) + g
        ph, pw = patch.shape[:2]
        oy = int(self._rng.integers(0, 256 - ph)) if ph < 256 else 0
        ox = int(self._rng.integers(0, 256 - pw)) if pw < 256 else 0
        patch += self._noise_pool[oy:oy + ph, ox:ox + pw][: patch.shape[0], : patch.shape[1]]
        np.clip(patch, 0, 255, out=patch)
        frame[y0:y1, x0:x1] = patch


class MovingTissueRenderer(CameraRenderer):
    """Frames of one camera whose tissue moves (:class:`servo.sim.motion.MovingSurface`).

    The texture is re-mapped every frame: the folded lines of sight are traced to the
    tissue (at its present pose) on a grid every ``grid_px`` pixels, the texture coordinates
    interpolated bilinearly to every pixel (the map is smooth: a projective map of a plane
    or a gently curved fold; ``tests/test_tissue_motion.py`` checks it against a full ray
    trace), and the texture sampled with one ``cv2.remap``. What is fixed to the endoscope
    (the mirror's aperture, vignetting and shading, specular glints) stays in place. About
    2 ms a frame at 640x480.
    """

    def __init__(self, rig: Rig, camera: str, config: RenderConfig | None = None,
                 *, texture: np.ndarray | None = None, grid_px: int = 16) -> None:
        self.cfg = cfg = config or RenderConfig()
        self.cam = cam = rig.cameras[camera]
        self.tissue = rig.tissue
        self._texture = _texture_for(rig, cfg, texture)
        h, w = cam.height_px, cam.width_px
        g = self._grid = int(grid_px)
        # Grid nodes at the centres of g x g cells, plus one ring outside the image, so that
        # cv2.resize's pixel-centre convention puts each node exactly on its pixel.
        gu = (np.arange(-1, w // g + 1) + 0.5) * g - 0.5
        gv = (np.arange(-1, h // g + 1) + 0.5) * g - 0.5
        u, v = np.meshgrid(gu, gv)
        _, self._P, self._dirs2, _, _ = _mirror_rays(rig, cam, u, v)
        self._grid_shape = u.shape
        # Fixed to the endoscope: the aperture, and the shading of the tissue at rest (the
        # fold moves by millimetres at 53 mm: the light changes by a few per cent).
        uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        dirs, P, dirs2, t1, in_aperture = _mirror_rays(rig, cam, uu, vv)
        self._extended = _ExtendedTissue(rig.tissue)
        t2 = self._extended.intersect(P, dirs2)
        X = P + np.nan_to_num(t2)[:, None] * dirs2
        normals = rig.tissue.normal_at(np.where(np.isfinite(t2)[:, None], X,
                                                rig.tissue.frame.centre_mm))
        shade = _shade(cam, dirs, dirs2, normals, t1, t2) * in_aperture
        self._shade = np.repeat(np.round(shade * 128).reshape(h, w, 1), 3, axis=2).astype(
            np.uint8)
        self._aperture = np.where(in_aperture.reshape(h, w, 1), 0, _APERTURE_LEVEL).astype(
            np.uint8).repeat(3, axis=2)
        self._glints = None
        if cfg.specular:
            layer = np.zeros((h, w, 3), np.float32)
            _add_speculars(layer, in_aperture.reshape(h, w), np.random.default_rng(cfg.seed + 17))
            self._glints = np.clip(layer, 0, 255).astype(np.uint8)
        rng = self._init_noise(camera)
        self._noise = []
        for _ in range(cfg.n_noise_frames):
            n = rng.normal(0.0, cfg.noise_sigma, (h, w, 3))
            self._noise.append((np.clip(n, 0, 255).astype(np.uint8),
                                np.clip(-n, 0, 255).astype(np.uint8)))
        self._init_spot_noise()
        self.background = self.clean_frame()

    def texture_map(self, time_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Texture pixel coordinates (map_x, map_y), each (H, W) float32, of every image
        pixel with the tissue at its pose at ``time_s`` (default: the tissue's present
        time); the tissue continued beyond its patch, and far outside the texture where a
        line of sight misses it. Reads nothing that the bench changes (a worker thread
        may render the next exposure)."""
        h, w = self.cam.height_px, self.cam.width_px
        g = self._grid
        if time_s is None:
            time_s = getattr(self.tissue, "time_s", None)
        t2 = self._extended.intersect(self._P, self._dirs2, time_s)
        X = self._P + np.nan_to_num(t2, nan=0.0)[:, None] * self._dirs2
        mx, my = _texture_maps(self._extended.surfaces(time_s)[0], self._texture, X,
                               self.tissue.half_size_mm)
        miss = ~np.isfinite(t2)
        mx[miss] = my[miss] = -1e4  # outside the texture: the deep colour
        gh, gw = self._grid_shape
        size = (gw * g, gh * g)
        map_x = cv2.resize(mx.reshape(gh, gw), size, interpolation=cv2.INTER_LINEAR)
        map_y = cv2.resize(my.reshape(gh, gw), size, interpolation=cv2.INTER_LINEAR)
        map_x = np.ascontiguousarray(map_x[g:g + h, g:g + w])
        map_y = np.ascontiguousarray(map_y[g:g + h, g:g + w])
        return map_x, map_y

    def clean_frame(self, time_s: float | None = None) -> np.ndarray:
        """Noise-free BGR frame (H, W, 3) of the tissue at its pose at ``time_s``."""
        map_x, map_y = self.texture_map(time_s)
        img = cv2.remap(self._texture, map_x, map_y, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=_DEEP_LEVEL)
        img = cv2.multiply(img, self._shade, scale=1.0 / 128)
        img = cv2.add(img, self._aperture)
        if self._glints is not None:
            img = cv2.add(img, self._glints)
        return img

    def render(self, view: SpotView | None, *, power: float = 1.0,
               clean: np.ndarray | None = None) -> np.ndarray:
        """The frame with the tissue at its present pose (or ``clean``, the
        :meth:`clean_frame` of this instant rendered ahead) and the spot of ``view``."""
        self.background = clean = self.clean_frame() if clean is None else clean
        self._k = (self._k + 1) % len(self._noise)
        plus, minus = self._noise[self._k]
        frame = cv2.subtract(cv2.add(clean, plus), minus)
        if view is not None and view.visible and power > 0:
            self._draw_spot(frame, view.uv_px, view.cov_px2, power)
        return frame


class _ExtendedTissue:
    """The tissue's surface continued beyond its patch (so that the interpolated texture
    map stays smooth at the patch's edge; the texture ends there): a wide cap or plane,
    moved with the tissue; rays that miss a cap meet the plane at its apex. Thread-safe:
    the moving surfaces are made per call, at the time asked."""

    def __init__(self, tissue) -> None:
        from .motion import MovingSurface
        from .surfaces import PlanarPatch, SphericalCap

        self.tissue = tissue
        self._motion = tissue.motion if isinstance(tissue, MovingSurface) else None
        rest = tissue.rest if self._motion is not None else tissue
        f = rest.frame
        plane = PlanarPatch(f.centre_mm, f.normal, f.axis_s, (1e4, 1e4))
        wide = plane
        if isinstance(rest, SphericalCap):
            r = rest.radius_mm / 1.5
            wide = SphericalCap(f.centre_mm, f.normal, f.axis_s, (r, r), rest.radius_mm)
        self._rest = (wide,) if wide is plane else (wide, plane)

    def surfaces(self, time_s: float | None = None) -> tuple:
        """The wide surface (and the plane behind a cap) at ``time_s`` (default: the
        tissue's present time)."""
        if self._motion is None:
            return self._rest
        from .motion import MovingSurface

        t = self.tissue.time_s if time_s is None else time_s
        return tuple(MovingSurface(s, self._motion, time_s=t) for s in self._rest)

    def intersect(self, P: np.ndarray, dirs: np.ndarray, time_s: float | None = None
                  ) -> np.ndarray:
        surfaces = self.surfaces(time_s)
        t = surfaces[0].intersect(P, dirs)
        if len(surfaces) > 1:
            miss = ~np.isfinite(t)
            if miss.any():
                t[miss] = surfaces[1].intersect(P[miss], dirs[miss])
        return t
