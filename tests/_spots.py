"""Synthetic endoscopic frames with a green laser spot, for the detector tests.

A scene is a procedural tissue background (smooth pink/grey texture, darker thin vessels,
illumination gradient and vignetting, optional black region outside the mirror aperture and
white specular streaks).  A frame is the scene plus an optional Gaussian spot (added mostly to
the green channel, then clipped at 255) plus Gaussian sensor noise, quantised to uint8 BGR.

Pixel convention: (0, 0) is the centre of the top-left pixel, u = column, v = row.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

SHAPE = (480, 640)

_PINK_BGR = np.array([150.0, 125.0, 195.0], dtype=np.float32)
_GREY_BGR = np.array([150.0, 150.0, 150.0], dtype=np.float32)


@dataclass(frozen=True)
class SpotSpec:
    """A laser spot: Gaussian amplitude*exp(-0.5 d^T C^-1 d) centred on (u, v)."""

    u: float
    v: float
    sigma_major_px: float
    sigma_minor_px: float
    angle_rad: float
    amplitude: float
    crosstalk_r: float = 0.1
    crosstalk_b: float = 0.1

    @property
    def cov_px2(self) -> np.ndarray:
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        rot = np.array([[c, -s], [s, c]])
        return rot @ np.diag([self.sigma_major_px**2, self.sigma_minor_px**2]) @ rot.T


@dataclass
class Scene:
    """Noise-free background (float32 BGR) and its valid (inside the aperture) mask."""

    clean: np.ndarray
    valid: np.ndarray
    clearance_px: np.ndarray  # distance to the nearest black or highlight pixel
    vessel_clearance_px: np.ndarray  # distance to the nearest vessel pixel
    noise_sigma: float
    # Lazily built: mono version, fixed noisy uint8 realisations for `render_local`.
    clean_mono: np.ndarray | None = None
    base: np.ndarray | None = None
    base_mono: np.ndarray | None = None


def _smooth_field(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """Zero-mean, unit-std random field with correlation length ~sigma_px.

    Large scales are drawn at a lower resolution and interpolated (same look, much cheaper).
    """
    h, w = shape
    factor = max(1, int(sigma_px // 4))
    small = rng.standard_normal((h // factor + 2, w // factor + 2)).astype(np.float32)
    small = cv2.GaussianBlur(small, (0, 0), sigma_px / factor)
    if factor > 1:
        big = cv2.resize(small, None, fx=factor, fy=factor, interpolation=cv2.INTER_CUBIC)
        small = big[factor : factor + h, factor : factor + w]
    field = small[:h, :w]
    return (field - field.mean()) / max(float(field.std()), 1e-6)


def _draw_vessels(rng: np.random.Generator, shape: tuple[int, int], count: int) -> np.ndarray:
    """Blurred mask (0..1) of thin curved dark vessels."""
    h, w = shape
    mask = np.zeros(shape, np.float32)
    for _ in range(count):
        pts = [np.array([rng.uniform(0, w), rng.uniform(0, h)])]
        heading = rng.uniform(0, 2 * math.pi)
        for _ in range(int(rng.integers(20, 60))):
            heading += rng.normal(0.0, 0.18)
            pts.append(pts[-1] + 8.0 * np.array([math.cos(heading), math.sin(heading)]))
        poly = np.round(np.array(pts)).astype(np.int32).reshape(-1, 1, 2)
        thickness = int(rng.integers(1, 3))
        cv2.polylines(mask, [poly], False, 1.0, thickness, cv2.LINE_AA)
    return np.clip(cv2.GaussianBlur(mask, (0, 0), 1.0), 0.0, 1.0)


def _illumination(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Multiplicative vignetting + linear gradient."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = w / 2 + rng.uniform(-80, 80), h / 2 + rng.uniform(-60, 60)
    r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (0.5 * math.hypot(w, h)) ** 2
    gain = 1.0 - rng.uniform(0.2, 0.45) * r2
    gx, gy = rng.uniform(-0.15, 0.15, 2)
    gain += gx * (xx / w - 0.5) + gy * (yy / h - 0.5)
    return gain


def draw_streaks(
    rng: np.random.Generator, img: np.ndarray, valid: np.ndarray, count: int
) -> np.ndarray:
    """Add white elongated specular highlights (aspect >= 3, length 10-40 px) in place.

    Returns the highlight layer (added to all channels).
    """
    h, w = valid.shape
    layer = np.zeros((h, w), np.float32)
    centres: list[tuple[float, float]] = []
    while len(centres) < count:
        cx, cy = rng.uniform(20, w - 20), rng.uniform(20, h - 20)
        if not valid[int(cy), int(cx)]:
            continue
        length = rng.uniform(10, 40)
        aspect = rng.uniform(3.0, 7.0)
        half_major = length / 2
        half_minor = max(half_major / aspect, 1.0)
        level = rng.uniform(120, 350)
        # 4 bits of sub-pixel precision for the drawing
        centre = (round(cx * 16), round(cy * 16))
        axes = (round(half_major * 16), round(half_minor * 16))
        cv2.ellipse(layer, centre, axes, rng.uniform(0, 180), 0, 360, level, -1, cv2.LINE_AA, 4)
        centres.append((cx, cy))
    layer = cv2.GaussianBlur(layer, (0, 0), rng.uniform(0.6, 1.0))
    img += layer[:, :, None]
    return layer


def make_scene(
    rng: np.random.Generator,
    *,
    shape: tuple[int, int] = SHAPE,
    black: bool = True,
    streaks: int = 0,
    vessels: bool = True,
    blotch: float = 0.15,
    blotch_px: float = 30.0,
    grain: float = 1.5,
    noise_sigma: float | None = None,
) -> Scene:
    """Procedural tissue background (noise free).

    ``blotch`` is the relative amplitude of the large smooth texture and ``blotch_px`` its
    correlation length, ``grain`` the amplitude (grey levels) of the fine texture.
    """
    h, w = shape
    tint = rng.uniform(0.0, 1.0)
    colour = tint * _PINK_BGR + (1.0 - tint) * _GREY_BGR
    brightness = rng.uniform(0.75, 1.05)
    low = _smooth_field(rng, shape, blotch_px)
    fine = _smooth_field(rng, shape, 2.5)
    # Luminance texture: large smooth blotches and a faint fine grain.
    lum = brightness * (1.0 + blotch * low) * _illumination(rng, shape)
    img = lum[:, :, None] * colour[None, None, :] + grain * fine[:, :, None]
    lines = np.zeros(shape, np.float32)
    if vessels:
        lines = _draw_vessels(rng, shape, int(rng.integers(3, 8)))
        depth = rng.uniform(0.15, 0.3)
        # Vessels are dark red: they absorb green and blue more than red.
        absorb = np.array([1.0, 1.0, 0.5], np.float32) * depth
        img *= 1.0 - lines[:, :, None] * absorb[None, None, :]
    valid = np.ones(shape, bool)
    if black:
        yy, xx = np.mgrid[0:h, 0:w]
        cx, cy = w / 2 + rng.uniform(-60, 60), h / 2 + rng.uniform(-40, 40)
        radius = rng.uniform(270, 340)
        valid = (xx - cx) ** 2 + (yy - cy) ** 2 < radius**2
        img[~valid] = 0.0
    free = valid.copy()
    if streaks:
        free &= draw_streaks(rng, img, valid, streaks) < 5.0
    clearance = cv2.distanceTransform(free.astype(np.uint8), cv2.DIST_L2, 5)
    no_vessel = (lines < 0.05).astype(np.uint8)
    vessel_clearance = cv2.distanceTransform(no_vessel, cv2.DIST_L2, 5)
    sigma = float(rng.uniform(2.0, 3.0)) if noise_sigma is None else noise_sigma
    return Scene(
        clean=img.astype(np.float32),
        valid=valid,
        clearance_px=clearance,
        vessel_clearance_px=vessel_clearance,
        noise_sigma=sigma,
    )


def random_spot(
    rng: np.random.Generator,
    scene: Scene,
    *,
    sigma_range_px: tuple[float, float] = (1.5, 4.0),
    amplitude_range: tuple[float, float] = (80.0, 500.0),
    max_aspect: float = 1.5,
    margin_px: int = 40,
    clearance_px: float = 25.0,
    vessel_clearance_px: float = 0.0,
) -> SpotSpec:
    """Random spot away from the image border, black regions and highlights (and vessels)."""
    h, w = scene.valid.shape
    while True:
        u = rng.uniform(margin_px, w - 1 - margin_px)
        v = rng.uniform(margin_px, h - 1 - margin_px)
        iu, iv = round(u), round(v)
        clear = scene.clearance_px[iv, iu] >= clearance_px
        if clear and scene.vessel_clearance_px[iv, iu] >= vessel_clearance_px:
            break
    sigma = rng.uniform(*sigma_range_px)
    aspect = rng.uniform(1.0, max_aspect)
    return SpotSpec(
        u=u,
        v=v,
        sigma_major_px=sigma * math.sqrt(aspect),
        sigma_minor_px=sigma / math.sqrt(aspect),
        angle_rad=rng.uniform(0, math.pi),
        amplitude=rng.uniform(*amplitude_range),
        crosstalk_r=rng.uniform(0.03, 0.15),
        crosstalk_b=rng.uniform(0.03, 0.15),
    )


def spot_layer(spot: SpotSpec, shape: tuple[int, int]) -> tuple[np.ndarray, slice, slice]:
    """Gaussian spot (amplitude 1) evaluated at integer pixel centres in a local window."""
    h, w = shape
    half = int(math.ceil(6.0 * spot.sigma_major_px)) + 2
    x0, x1 = max(int(spot.u) - half, 0), min(int(spot.u) + half + 1, w)
    y0, y1 = max(int(spot.v) - half, 0), min(int(spot.v) + half + 1, h)
    xx, yy = np.meshgrid(np.arange(x0, x1) - spot.u, np.arange(y0, y1) - spot.v)
    inv = np.linalg.inv(spot.cov_px2)
    d2 = inv[0, 0] * xx**2 + 2 * inv[0, 1] * xx * yy + inv[1, 1] * yy**2
    return np.exp(-0.5 * d2).astype(np.float32), slice(y0, y1), slice(x0, x1)


def add_spot(img: np.ndarray, spot: SpotSpec) -> None:
    """Add the spot to a float image in place.

    BGR: green plus a little red/blue crosstalk.  2D (mono camera): the full amplitude.
    """
    gauss, rows, cols = spot_layer(spot, img.shape[:2])
    if img.ndim == 2:
        img[rows, cols] += gauss * spot.amplitude
        return
    gains = np.array([spot.crosstalk_b, 1.0, spot.crosstalk_r], np.float32) * spot.amplitude
    img[rows, cols] += gauss[:, :, None] * gains[None, None, :]


def _quantise(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _clean(scene: Scene, mono: bool) -> np.ndarray:
    if not mono:
        return scene.clean
    if scene.clean_mono is None:
        scene.clean_mono = cv2.cvtColor(scene.clean, cv2.COLOR_BGR2GRAY)
    return scene.clean_mono


def render(
    scene: Scene,
    rng: np.random.Generator,
    spots: tuple[SpotSpec, ...] = (),
    *,
    mono: bool = False,
) -> np.ndarray:
    """Full frame: scene + spots + fresh full-frame sensor noise, uint8 BGR (or 2D if mono)."""
    img = _clean(scene, mono).copy()
    for spot in spots:
        add_spot(img, spot)
    img += scene.noise_sigma * rng.standard_normal(img.shape, dtype=np.float32)
    return _quantise(img)


def render_local(
    scene: Scene, rng: np.random.Generator, spot: SpotSpec, *, mono: bool = False
) -> np.ndarray:
    """Fast frame for statistics: fixed noisy base, fresh noise only around the spot.

    Statistically identical to `render` as far as a detector looking near the spot is
    concerned (the spot and the 48 px around it are re-rendered), but ~20x cheaper, so
    hundreds of frames stay within the test time budget.
    """
    half_px = 48
    key = "base_mono" if mono else "base"
    if getattr(scene, key) is None:
        setattr(scene, key, render(scene, np.random.default_rng(12345), mono=mono))
    out = getattr(scene, key).copy()
    h, w = scene.valid.shape
    y0, y1 = max(int(spot.v) - half_px, 0), min(int(spot.v) + half_px + 1, h)
    x0, x1 = max(int(spot.u) - half_px, 0), min(int(spot.u) + half_px + 1, w)
    patch = _clean(scene, mono)[y0:y1, x0:x1].copy()
    add_spot(patch, dataclasses.replace(spot, u=spot.u - x0, v=spot.v - y0))
    patch += scene.noise_sigma * rng.standard_normal(patch.shape, dtype=np.float32)
    out[y0:y1, x0:x1] = _quantise(patch)
    return out


def to_gray(bgr: np.ndarray) -> np.ndarray:
    """Grayscale conversion of a colour frame (the spot is then only ~60 % as bright)."""
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)


def ring_mask(u: float, v: float, inner_px: float, outer_px: float,
              shape: tuple[int, int] = SHAPE) -> np.ndarray:
    """(H, W) bool: the pixels between ``inner_px`` and ``outer_px`` of (u, v), an
    instrument over the tissue around a spot that leaves the spot itself in view (for the
    simulated bench's ``covers``)."""
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    r = np.hypot(xx - u, yy - v)
    return (r > inner_px) & (r < outer_px)
