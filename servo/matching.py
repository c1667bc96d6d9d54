"""Stereo target matching: where is the surgeon's clicked point in the other image?

The match lies on the epipolar line of the clicked pixel (F between the two cameras, from
the weak calibration); along it, the best normalised cross-correlation of the tissue
texture around the click wins (``cv2.matchTemplate`` on a band around the line).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Match", "epipolar_line", "match_along_epipolar"]


@dataclass(frozen=True)
class Match:
    """Matched pixel in the other image, its NCC score (-1..1) and the runner-up score."""

    uv_px: np.ndarray
    score: float
    second_score: float


def epipolar_line(F_ab: np.ndarray, uv_a_px: np.ndarray) -> np.ndarray:
    """Line ``(a, b, c)`` in image b, ``a u + b v + c = 0``, normalised so ``a^2 + b^2 = 1``,
    of pixel ``uv_a_px`` in image a, for ``p_b^T F_ab p_a = 0``."""
    line = F_ab @ np.array([uv_a_px[0], uv_a_px[1], 1.0])
    return line / np.hypot(line[0], line[1])


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img


def match_along_epipolar(
    image_a: np.ndarray,
    uv_a_px: np.ndarray,
    image_b: np.ndarray,
    F_ab: np.ndarray,
    *,
    half_patch_px: int = 12,
    search_centre_px: np.ndarray | None = None,
    search_half_px: float | None = None,
    min_texture: float = 2.0,
) -> Match | None:
    """Find ``uv_a_px`` of image a in image b along its epipolar line.

    Parameters
    ----------
    image_a, image_b : (H, W) or (H, W, 3) uint8 images.
    uv_a_px : (2,) clicked pixel in image a.
    F_ab : (3, 3) fundamental matrix in pixels, ``p_b^T F_ab p_a = 0``.
    half_patch_px : half size of the correlation window.
    search_centre_px, search_half_px : limit the search to a segment of the line (paths).
    min_texture : minimum std of the template's grey levels (no match on a flat patch).

    Returns
    -------
    The best match (sub-pixel along the line), or None when the template is out of the image
    or textureless, or the line does not cross image b.
    """
    ga, gb = _gray(image_a), _gray(image_b)
    h, w = gb.shape
    r = int(half_patch_px)
    u0, v0 = int(round(uv_a_px[0])), int(round(uv_a_px[1]))
    if not (r <= u0 < ga.shape[1] - r and r <= v0 < ga.shape[0] - r):
        return None
    tmpl = ga[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1]
    if float(tmpl.std()) < min_texture:
        return None
    a, b, c = epipolar_line(F_ab, uv_a_px)
    # Parametrise the line by its longer image axis and sample it every pixel.
    if abs(b) >= abs(a):  # mostly horizontal: v = -(a u + c) / b
        us = np.arange(r, w - r, dtype=float)
        pts = np.column_stack([us, -(a * us + c) / b])
    else:
        vs = np.arange(r, h - r, dtype=float)
        pts = np.column_stack([-(b * vs + c) / a, vs])
    if search_centre_px is not None and search_half_px is not None:
        d = np.linalg.norm(pts - np.asarray(search_centre_px, float), axis=1)
        pts = pts[d <= search_half_px]
    inside = (pts[:, 0] >= r) & (pts[:, 0] < w - r - 1) & (pts[:, 1] >= r) & (
        pts[:, 1] < h - r - 1)
    pts = pts[inside]
    if len(pts) < 3:
        return None
    # Score every candidate with one matchTemplate per candidate row band would be costly;
    # instead correlate the template over the band's bounding box once and read the scores.
    x0 = int(np.floor(pts[:, 0].min())) - r
    x1 = int(np.ceil(pts[:, 0].max())) + r + 1
    y0 = int(np.floor(pts[:, 1].min())) - r
    y1 = int(np.ceil(pts[:, 1].max())) + r + 1
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, w), min(y1, h)
    region = gb[y0:y1, x0:x1]
    if region.shape[0] < tmpl.shape[0] or region.shape[1] < tmpl.shape[1]:
        return None
    ncc = cv2.matchTemplate(region, tmpl, cv2.TM_CCOEFF_NORMED)
    # Score at each line sample: bilinear read of the NCC map at (centre - r - offset).
    mx = pts[:, 0] - r - x0
    my = pts[:, 1] - r - y0
    scores = cv2.remap(ncc, mx.astype(np.float32).reshape(1, -1),
                       my.astype(np.float32).reshape(1, -1), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0).ravel()
    k = int(np.argmax(scores))
    best = float(scores[k])
    # Runner-up: the best score away from the peak (ambiguity measure).
    far = np.abs(np.arange(len(scores)) - k) > 2 * r
    second = float(scores[far].max()) if far.any() else -1.0
    # Sub-pixel: parabola through the peak and its neighbours along the line.
    if 0 < k < len(scores) - 1:
        s0, s1, s2 = scores[k - 1], scores[k], scores[k + 1]
        denom = s0 - 2 * s1 + s2
        off = 0.5 * (s0 - s2) / denom if denom < 0 else 0.0
        off = float(np.clip(off, -0.5, 0.5))
        uv = pts[k] + off * (pts[k + 1] - pts[k])
    else:
        uv = pts[k]
    return Match(uv, best, second)
