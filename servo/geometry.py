"""Projective geometry of the paper's Section 3 (eqs. 1-9): mirror reflection, pinhole
projection, bearings.

Conventions
-----------
- Points are 3-vectors in millimetres (``_mm``); homogeneous 4-vectors where stated.
- A plane ``(n, d)`` is the set of points ``X`` with ``n . X = d`` (``n`` unit normal, ``d``
  signed distance of the frame origin to the plane along ``n``).
- Poses are 4x4 homogeneous matrices ``a_T_b`` mapping coordinates in frame ``b`` to frame
  ``a``; ``a_R_b`` is its rotation block.
- Pixels follow OpenCV: ``(0, 0)`` is the centre of the top-left pixel, ``u`` is the column.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "bearings2pixels",
    "check_vector",
    "cross_residual",
    "pixels2bearings",
    "pose_from_rotation_translation",
    "pose_inverse",
    "reflect_directions",
    "reflect_points",
    "reflect_pose",
    "reflection_matrix",
    "rotation_about_axis",
    "skew",
    "transform_points",
    "unit",
    "world2image",
]


def check_vector(value: object, name: str, *, size: int = 3, nonzero: bool = False) -> np.ndarray:
    """Return ``value`` as a finite float vector of ``size`` entries, or raise ValueError.

    The error message names the argument, as the project's standards require.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric vector of {size} entries") from exc
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if nonzero and not np.any(arr):
        raise ValueError(f"{name} must not be the zero vector")
    return arr


def unit(v: np.ndarray, name: str = "v") -> np.ndarray:
    """Normalise a vector (or the last axis of an array of vectors); ValueError on zero."""
    v = np.asarray(v, dtype=float)
    if v.ndim == 1:  # fast path: the loop normalises single vectors many times per period
        n1 = math.sqrt(float(v @ v))
        if n1 == 0.0 or not math.isfinite(n1):
            raise ValueError(f"{name} must be finite and non-zero")
        return v / n1
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(norm)):
        raise ValueError(f"{name} must be finite and non-zero")
    return v / norm


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v]x`` such that ``skew(a) @ b == cross(a, b)``; shape (3, 3)."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_about_axis(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Active rotation matrix (Rodrigues) of ``angle_rad`` about the unit ``axis``; (3, 3)."""
    a = unit(axis, "axis")
    k = skew(a)
    return np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k)


def pose_from_rotation_translation(a_R_b: np.ndarray, a_t_b: np.ndarray) -> np.ndarray:
    """4x4 pose ``a_T_b`` from a rotation (3, 3) and the origin of ``b`` in ``a`` (3,)."""
    T = np.eye(4)
    T[:3, :3] = a_R_b
    T[:3, 3] = a_t_b
    return T


def pose_inverse(a_T_b: np.ndarray) -> np.ndarray:
    """``b_T_a`` from ``a_T_b`` (rigid transforms only)."""
    R = a_T_b[:3, :3]
    t = a_T_b[:3, 3]
    return pose_from_rotation_translation(R.T, -R.T @ t)


def transform_points(a_T_b: np.ndarray, b_X: np.ndarray) -> np.ndarray:
    """Map points (..., 3) from frame ``b`` to frame ``a``."""
    b_X = np.asarray(b_X, dtype=float)
    return b_X @ a_T_b[:3, :3].T + a_T_b[:3, 3]


def reflection_matrix(n: np.ndarray, d_mm: float) -> np.ndarray:
    """Reflection through the plane ``n . X = d`` as a 4x4 homogeneous matrix, eq. (2).

    ``D = [[I - 2 n n^T, 2 d n], [0, 1]]``; ``D`` is an involution (``D @ D == I``) with
    determinant -1, so it maps a right-handed frame to a left-handed one.

    Parameters
    ----------
    n : (3,) unit normal of the mirror plane.
    d_mm : signed offset of the plane from the frame origin along ``n``.
    """
    n = unit(check_vector(n, "n", nonzero=True), "n")
    if not np.isfinite(d_mm):
        raise ValueError("d_mm must be finite")
    D = np.eye(4)
    D[:3, :3] -= 2.0 * np.outer(n, n)
    D[:3, 3] = 2.0 * d_mm * n
    return D


def reflect_points(D: np.ndarray, X_mm: np.ndarray) -> np.ndarray:
    """Reflected points ``X_R = D X`` (eqs. 1, 3, 4) for points of shape (..., 3)."""
    return transform_points(D, X_mm)


def reflect_directions(D: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Reflected free vectors (directions) of shape (..., 3): only the linear part of D acts."""
    return np.asarray(v, dtype=float) @ D[:3, :3].T


def reflect_pose(D: np.ndarray, w_T_a: np.ndarray) -> np.ndarray:
    """Mirror image of a frame: ``D @ w_T_a``.

    The result has a rotation block of determinant -1 (a left-handed, virtual frame), which is
    what a camera seen in a mirror is. Use it for projection, not as a rigid pose.
    """
    return D @ w_T_a


def world2image(K: np.ndarray, c_T_w: np.ndarray, w_X_mm: np.ndarray) -> np.ndarray:
    """Pinhole projection ``p ~ K I_{3x4} c_T_w X`` of points (N, 3) to pixels (N, 2), eq. (5).

    Points behind the camera give NaN rows (they have no image).
    """
    c_X = transform_points(c_T_w, np.atleast_2d(w_X_mm))
    with np.errstate(divide="ignore", invalid="ignore"):
        p = c_X @ K.T
        uv = p[:, :2] / p[:, 2:3]
    uv[c_X[:, 2] <= 0] = np.nan
    return uv


def pixels2bearings(K: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """Unit bearings ``x = K^-1 p / |K^-1 p|`` (eq. 7) of pixels (N, 2) or (2,); same leading
    shape with a last axis of 3."""
    uv = np.asarray(uv_px, dtype=float)
    ph = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    x = ph @ np.linalg.inv(K).T
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def bearings2pixels(K: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) of bearings (..., 3) in the camera frame (inverse of eq. 7)."""
    p = np.asarray(x, dtype=float) @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[..., :2] / p[..., 2:3]


def cross_residual(x: np.ndarray, G: np.ndarray, X_h: np.ndarray) -> np.ndarray:
    """Cross-product form of the projection, ``[x]x G X`` (eqs. 6, 9); zero when ``x`` is the
    bearing of ``X``.

    Parameters
    ----------
    x : (3,) bearing ``K^-1 p`` (any scale).
    G : (3, 4) ``I_{3x4} c_T_w D`` (eq. 8), or ``I_{3x4} c_T_w`` without a mirror.
    X_h : (4,) homogeneous point.
    """
    return np.cross(x, G @ X_h)
