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


def render_background(rig: Rig, cam: Camera, cfg: RenderConfig,
                      texture: np.ndarray | None = None) -> np.ndarray:
    """Noise-free BGR image (H, W, 3) of the tissue seen by ``cam`` through the mirror."""
    h, w = cam.height_px, cam.width_px
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    dirs = pix @ np.linalg.inv(cam.K).T @ cam.w_T_c[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    c = cam.centre_mm
    t1, in_aperture = rig.aux.intersect(np.broadcast_to(c, dirs.shape), dirs)
    P = c + np.nan_to_num(t1)[:, None] * dirs
    n = rig.aux.normal
    dirs2 = dirs - 2.0 * (dirs @ n)[:, None] * n
    t2 = rig.tissue.intersect(P, dirs2)
    hit = in_aperture & np.isfinite(t2)
    X = P + np.nan_to_num(t2)[:, None] * dirs2
    tissue = rig.tissue
    if texture is None:
        hs, ht = tissue.half_size_mm
        texture = tissue_texture((2 * hs, 2 * ht), px_per_mm=cfg.texture_px_per_mm,
                                 seed=cfg.seed)
    st = tissue.texture_coords(X)
    hs, ht = tissue.half_size_mm
    ppmm = texture.shape[1] / (2 * hs)
    map_x = ((st[:, 0] + hs) * ppmm - 0.5).reshape(h, w).astype(np.float32)
    map_y = ((st[:, 1] + ht) * ppmm - 0.5).reshape(h, w).astype(np.float32)
    img = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    # Light comes from the endoscope tip, beside the cameras, through the same mirror:
    # Lambert term, inverse-square fall-off along the folded path, lens vignetting.
    normals = tissue.normal_at(np.where(hit[:, None], X, tissue.frame.centre_mm))
    lambert = np.clip(-(dirs2 * normals).sum(axis=1), 0.0, 1.0)
    path = np.nan_to_num(t1) + np.nan_to_num(t2)
    falloff = (53.0 / np.maximum(path, 1.0)) ** 2
    cos_off = dirs @ cam.w_T_c[:3, 2]
    shade = 0.75 * (0.35 + 0.75 * lambert) * falloff * cos_off**4
    shade = np.clip(shade, 0.0, 1.25).reshape(h, w, 1).astype(np.float32)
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
        rng = np.random.default_rng(self.cfg.seed + zlib.crc32(camera.encode()) % 1000)
        self._rng = rng
        bank = []
        for _ in range(self.cfg.n_noise_frames):
            noise = rng.normal(0.0, self.cfg.noise_sigma, self.background.shape)
            bank.append(np.clip(self.background + noise, 0, 255).astype(np.uint8))
        self._bank = bank
        self._k = 0
        self._colour = np.array(self.cfg.spot_colour, np.float32)
        # Fresh-looking noise for the spot window without drawing normals every frame: a
        # pool much larger than a window, read at a random offset.
        self._noise_pool = rng.normal(0.0, self.cfg.noise_sigma, (256, 256, 3)).astype(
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
