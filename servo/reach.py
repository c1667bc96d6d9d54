"""Can the laser be put there? Checks a desired spot with what the console knows: the
images and the weak calibration (never the bench's true poses)."""

from __future__ import annotations

import cv2
import numpy as np

from .geometry import pixels2bearings, unit
from .mirror import TipTiltGeometry

__all__ = ["beam_direction_for_targets", "field_of_view_mask", "mirror_angles_for"]


def field_of_view_mask(image: np.ndarray, *, min_level: int = 40) -> np.ndarray:
    """Boolean (H, W) mask of the pixels that show lit tissue through the auxiliary mirror.

    Outside the mirror's aperture the camera sees the dark endoscope housing, and past the
    tissue the dark depth of the larynx: both are far darker than lit mucosa. The image is
    smoothed first so that vessels and noise do not punch holes in the mask.
    """
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    return cv2.blur(gray, (9, 9)) >= min_level


def beam_direction_for_targets(
    targets_px: dict[str, np.ndarray],
    K: dict[str, np.ndarray],
    F: dict[str, np.ndarray],
    c_R_m: np.ndarray | None = None,
) -> np.ndarray:
    """Beam direction ``m_z`` (3,) that puts the spot at the desired pixels.

    Stereo: the beam lies on the epipolar great circle of each camera (``m_z^T F_c x_c =
    0``), so ``m_z ~ (F_L x_L) x (F_R x_R)``. Mono: the depth is unknown; the rotation
    estimate ``m_R_c x`` projected onto the camera's epipolar circle is used.
    """
    cams = list(targets_px)
    x = {c: pixels2bearings(K[c], np.asarray(targets_px[c], float)) for c in cams}
    if len(cams) >= 2:
        a, b = cams[:2]
        z = np.cross(F[a] @ x[a], F[b] @ x[b])
    else:
        c = cams[0]
        R = np.eye(3) if c_R_m is None else c_R_m
        n = unit(F[c] @ x[c], "epipolar normal")
        z0 = R.T @ x[c]
        z = z0 - (z0 @ n) * n
    z = unit(z, "beam direction")
    return z if z[2] > 0 else -z


def mirror_angles_for(kinematics: TipTiltGeometry, m_z: np.ndarray) -> np.ndarray | None:
    """Mirror angles (2,) for a beam direction, or None when no real angles give it."""
    try:
        return kinematics.angles_for_direction(m_z)
    except ValueError:
        return None
