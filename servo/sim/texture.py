"""Procedural vocal-fold-like texture (no image files): pink/grey mucosa with vessels."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["tissue_texture"]


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], scale_px: float) -> np.ndarray:
    """Zero-mean, unit-std noise with features of about ``scale_px``."""
    # Blur at a reduced resolution and upsample: a large-sigma blur at full size is slow.
    f = max(1, int(scale_px // 4))
    small = (max(2, shape[0] // f), max(2, shape[1] // f))
    n = rng.standard_normal(small).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), scale_px / f)
    n = cv2.resize(n, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return (n - n.mean()) / (n.std() + 1e-9)


def tissue_texture(
    size_mm: tuple[float, float],
    *,
    px_per_mm: float = 25.0,
    seed: int = 7,
    n_vessels: int = 14,
) -> np.ndarray:
    """BGR uint8 texture covering ``size_mm`` (width along s, height along t).

    Pink-to-grey mucosa modulated at several scales, with thin darker-red branching vessels;
    smooth at the laser-spot scale so that it looks like tissue, not like noise.
    """
    w = int(round(size_mm[0] * px_per_mm))
    h = int(round(size_mm[1] * px_per_mm))
    rng = np.random.default_rng(seed)
    coarse = _smooth_noise(rng, (h, w), 3.0 * px_per_mm)
    medium = _smooth_noise(rng, (h, w), 0.8 * px_per_mm)
    fine = _smooth_noise(rng, (h, w), 0.12 * px_per_mm)
    pink = np.array([150.0, 140.0, 215.0], np.float32)  # B, G, R
    grey = np.array([165.0, 165.0, 185.0], np.float32)
    mix = np.clip(0.5 + 0.25 * coarse, 0.0, 1.0)[..., None]
    img = pink * (1 - mix) + grey * mix
    img *= (1.0 + 0.08 * medium + 0.025 * fine)[..., None]
    vessels = np.zeros((h, w), np.float32)
    for _ in range(n_vessels):
        pts = [rng.uniform([0, 0], [w, h])]
        heading = rng.uniform(0, 2 * np.pi)
        for _ in range(int(rng.integers(8, 20))):
            heading += rng.normal(0, 0.35)
            step = rng.uniform(0.6, 1.5) * px_per_mm
            pts.append(pts[-1] + step * np.array([np.cos(heading), np.sin(heading)]))
        width = max(1, int(round(rng.uniform(0.04, 0.12) * px_per_mm)))
        cv2.polylines(vessels, [np.array(pts, np.int32)], False, float(rng.uniform(0.4, 1.0)),
                      width, cv2.LINE_AA)
    vessels = cv2.GaussianBlur(vessels, (0, 0), 0.06 * px_per_mm)
    vessel_col = np.array([95.0, 70.0, 160.0], np.float32)
    v = np.clip(vessels, 0, 1)[..., None]
    img = img * (1 - 0.7 * v) + vessel_col * 0.7 * v
    return np.clip(img, 0, 255).astype(np.uint8)
