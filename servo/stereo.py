"""Metric stereo: where the spot is on the tissue, in mm, from the two cameras.

The weak calibration (:mod:`servo.calibration`) is enough to servo, but the dose on the
tissue (:mod:`servo.dose`) and speeds in mm/s need lengths. They come from the same scan:

1. The relative pose of the cameras up to scale: the essential matrix of the left/right spot
   pairs (OpenCV's ``findEssentialMat`` on normalised coordinates, RANSAC) and
   ``recoverPose`` give ``r_R_l`` and a unit ``r_t_l`` with ``r_X = r_R_l l_X + r_t_l``.
2. The scale: the calibration target is stepped *along its normal* by known offsets (mm)
   (``target_offsets_mm``, as with a step target on a bench). The spots triangulated at each
   depth lie on parallel planes; their distances along the common normal, regressed on the
   offsets, give mm per unit of the unit baseline.
3. The tissue plane: the plane fitted to the spots at the depth nearest to 0 (where the
   tissue is on the simulated bench; on a real bench, where the target stood). It gives the
   2-D tissue coordinates of the dose map (``e1`` along the left image's u, ``e2`` along its
   v) and, in mono mode, the surface a left-camera ray is intersected with.

Everything is in the *left camera frame* ``l`` (mm). The cameras look through the auxiliary
mirror, so these are the virtual points ``D X`` behind it (eq. 15); a reflection preserves
lengths and areas, so distances and fluence on the tissue are the same.

Accuracy on the simulated Table II bench (5 mm baseline, f = 1100 px, tissue ~55 mm away):
see ``tests/test_stereo.py``, which checks distances against the ray-traced ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["MetricStereo", "TissuePlane", "metric_stereo_from_scan"]


def _normalised(K: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """Normalised image coordinates (N, 2): ``K^-1 p`` without its third component."""
    uv = np.asarray(uv_px, float).reshape(-1, 2)
    return cv2.undistortPoints(uv.reshape(-1, 1, 2), np.asarray(K, float), None).reshape(-1, 2)


@dataclass(frozen=True)
class TissuePlane:
    """A plane in the left camera frame with 2-D coordinates on it (mm).

    Attributes
    ----------
    origin_mm : (3,) the point with tissue coordinates (0, 0).
    e1, e2 : (3,) orthonormal in-plane axes (``e1`` along the left image's u, ``e2`` along
        its v).
    """

    origin_mm: np.ndarray
    e1: np.ndarray
    e2: np.ndarray

    @property
    def normal(self) -> np.ndarray:
        """(3,) unit normal ``e1 x e2`` (towards the camera or away from it: ``e1`` and
        ``e2`` follow the image's u and v)."""
        return np.cross(self.e1, self.e2)

    def to_2d(self, l_X_mm: np.ndarray) -> np.ndarray:
        """Tissue coordinates (..., 2) of points (..., 3): their projection on the plane."""
        d = np.asarray(l_X_mm, float) - self.origin_mm
        return np.stack([d @ self.e1, d @ self.e2], axis=-1)

    def from_2d(self, p_mm: np.ndarray) -> np.ndarray:
        """Points (..., 3) of tissue coordinates (..., 2)."""
        p = np.asarray(p_mm, float)
        return self.origin_mm + p[..., :1] * self.e1 + p[..., 1:2] * self.e2

    def intersect_ray_mm(self, l_dir: np.ndarray) -> np.ndarray | None:
        """Where the ray from the left camera centre along ``l_dir`` (3,) meets the plane
        (3,), or None when it is parallel to it or the plane is behind the camera."""
        n = self.normal
        den = float(np.asarray(l_dir, float) @ n)
        if abs(den) < 1e-12:
            return None
        s = float(self.origin_mm @ n) / den
        return None if s <= 0 else s * np.asarray(l_dir, float)

    def to_json(self) -> dict:
        return {"origin_mm": self.origin_mm.tolist(), "e1": self.e1.tolist(),
                "e2": self.e2.tolist()}

    @classmethod
    def from_json(cls, data: dict) -> TissuePlane:
        return cls(*(np.asarray(data[k], float).reshape(3) for k in ("origin_mm", "e1", "e2")))

    @classmethod
    def fit(cls, l_X_mm: np.ndarray) -> TissuePlane:
        """Least-squares plane through points (N, 3), N >= 3, centred on their centroid."""
        X = np.asarray(l_X_mm, float).reshape(-1, 3)
        if len(X) < 3:
            raise ValueError(f"l_X_mm needs at least 3 points to fit a plane, got {len(X)}")
        c = X.mean(axis=0)
        n = np.linalg.svd(X - c)[2][2]
        if n @ c > 0:  # the normal faces the camera
            n = -n
        e1 = np.array([1.0, 0.0, 0.0]) - n[0] * n  # the camera's x axis, in the plane
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        if e2[1] < 0:  # along the image's v (the camera's y), whatever the normal's sign
            e2 = -e2
        return cls(c, e1, e2)


@dataclass(frozen=True)
class MetricStereo:
    """The calibrated stereo pair in mm: ``r_X = r_R_l l_X + r_t_l_mm``.

    Attributes
    ----------
    K_left, K_right : (3, 3) intrinsics.
    r_R_l : (3, 3) rotation from the left camera frame to the right one.
    r_t_l_mm : (3,) the left camera frame's origin in the right one (mm).
    tissue : the reference tissue plane (see the module docstring).
    """

    K_left: np.ndarray
    K_right: np.ndarray
    r_R_l: np.ndarray
    r_t_l_mm: np.ndarray
    tissue: TissuePlane

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.r_t_l_mm))

    def projection(self, camera: str) -> np.ndarray:
        """The 3x4 projection matrix of ``camera`` ("left" | "right") on left-frame points."""
        if camera == "left":
            return self.K_left @ np.hstack([np.eye(3), np.zeros((3, 1))])
        if camera == "right":
            return self.K_right @ np.hstack([self.r_R_l, self.r_t_l_mm.reshape(3, 1)])
        raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")

    def triangulate_mm(self, uv_left_px: np.ndarray, uv_right_px: np.ndarray) -> np.ndarray:
        """Points (N, 3) or (3,) in the left frame (mm) from matching pixels (N, 2) or (2,)
        (linear triangulation, ``cv2.triangulatePoints``)."""
        single = np.asarray(uv_left_px).ndim == 1
        pl = np.asarray(uv_left_px, float).reshape(-1, 2)
        pr = np.asarray(uv_right_px, float).reshape(-1, 2)
        if pl.shape != pr.shape:
            raise ValueError("uv_left_px and uv_right_px must hold the same number of pixels")
        Xh = cv2.triangulatePoints(self.projection("left"), self.projection("right"),
                                   pl.T.copy(), pr.T.copy())
        X = (Xh[:3] / Xh[3]).T
        return X[0] if single else X

    def on_tissue_mm(self, uv_left_px: np.ndarray) -> np.ndarray | None:
        """The left camera's ray through a pixel (2,) met with the tissue plane: (3,) mm."""
        d = np.linalg.solve(self.K_left, np.array([uv_left_px[0], uv_left_px[1], 1.0]))
        return self.tissue.intersect_ray_mm(d)

    def tissue2image(self, camera: str) -> np.ndarray:
        """Homography (3, 3) from tissue coordinates (x, y, 1) (mm) to ``camera`` pixels."""
        t = self.tissue
        A = np.column_stack([t.e1, t.e2, t.origin_mm])  # plane -> left frame
        if camera == "left":
            return self.K_left @ A
        if camera == "right":
            return self.K_right @ np.column_stack([self.r_R_l @ t.e1, self.r_R_l @ t.e2,
                                                   self.r_R_l @ t.origin_mm + self.r_t_l_mm])
        raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")

    def image2tissue_mm(self, camera: str, uv_px: np.ndarray) -> np.ndarray:
        """Tissue coordinates (..., 2) of pixels (..., 2) of ``camera``, through the tissue
        plane (the inverse of :meth:`tissue2image`)."""
        uv = np.asarray(uv_px, float)
        h = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
        t = h @ np.linalg.inv(self.tissue2image(camera)).T
        return t[..., :2] / t[..., 2:3]

    def px_per_mm(self, camera: str, uv_px: np.ndarray) -> float:
        """The image scale (px per mm on the tissue plane) at pixel ``uv_px`` (2,) of
        ``camera``: the square root of the area ratio, from the Jacobian of the plane's
        homography there (a tilted tissue is foreshortened along its slope)."""
        H = self.tissue2image(camera)
        p = self.image2tissue_mm(camera, np.asarray(uv_px, float))
        h = H @ np.array([p[0], p[1], 1.0])
        x = h[:2] / h[2]
        J = (H[:2, :2] - np.outer(x, H[2, :2])) / h[2]
        return float(np.sqrt(abs(np.linalg.det(J))))

    def to_json(self) -> dict:
        return {"K_left": self.K_left.tolist(), "K_right": self.K_right.tolist(),
                "r_R_l": self.r_R_l.tolist(), "r_t_l_mm": self.r_t_l_mm.tolist(),
                "tissue": self.tissue.to_json()}

    @classmethod
    def from_json(cls, data: dict) -> MetricStereo:
        try:
            out = cls(np.asarray(data["K_left"], float), np.asarray(data["K_right"], float),
                      np.asarray(data["r_R_l"], float), np.asarray(data["r_t_l_mm"], float),
                      TissuePlane.from_json(data["tissue"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"malformed metric stereo in the calibration: {exc}") from None
        if out.K_left.shape != (3, 3) or out.r_R_l.shape != (3, 3) or out.r_t_l_mm.shape != (3,):
            raise ValueError("malformed metric stereo in the calibration (matrix shapes)")
        return out


def metric_stereo_from_scan(K_left: np.ndarray, K_right: np.ndarray, uv_left_px: np.ndarray,
                            uv_right_px: np.ndarray, offsets_mm: np.ndarray) -> MetricStereo:
    """The metric stereo pair from a calibration scan (see the module docstring).

    Parameters
    ----------
    K_left, K_right : (3, 3) intrinsics.
    uv_left_px, uv_right_px : (N, 2) the spot in both images, same scan pose per row.
    offsets_mm : (N,) the target's offset along its normal at each pose (>= 2 distinct).
    """
    pl = np.asarray(uv_left_px, float).reshape(-1, 2)
    pr = np.asarray(uv_right_px, float).reshape(-1, 2)
    off = np.asarray(offsets_mm, float).reshape(-1)
    if not (len(pl) == len(pr) == len(off)):
        raise ValueError("uv_left_px, uv_right_px and offsets_mm must have the same length")
    levels = np.unique(off)
    if len(levels) < 2:
        raise ValueError("offsets_mm needs at least two distinct depths for the scale")
    if len(pl) < 8:
        raise ValueError(f"metric stereo needs at least 8 spot pairs, got {len(pl)}")
    nl, nr = _normalised(K_left, pl), _normalised(K_right, pr)
    f = 0.5 * (K_left[0, 0] + K_right[0, 0])
    E, mask = cv2.findEssentialMat(nl, nr, np.eye(3), method=cv2.RANSAC, prob=0.9999,
                                   threshold=1.0 / f)
    if E is None or E.shape != (3, 3):
        raise ValueError("no essential matrix fits the left/right spot pairs")
    _, R, t, _ = cv2.recoverPose(E, nl, nr, np.eye(3), mask=mask.copy())
    t = t.reshape(3)
    inl = mask.reshape(-1).astype(bool)
    unit_pair = MetricStereo(np.asarray(K_left, float), np.asarray(K_right, float), R, t,
                             TissuePlane(np.zeros(3), np.array([1.0, 0, 0]),
                                         np.array([0, 1.0, 0])))
    X = unit_pair.triangulate_mm(pl[inl], pr[inl])
    o = off[inl]
    # A common normal: the plane of the depth-0 (nearest) points.
    zero = levels[np.argmin(np.abs(levels))]
    ref = TissuePlane.fit(X[o == zero])
    n = ref.normal
    used = [lv for lv in levels if np.sum(o == lv) >= 3]
    if len(used) < 2:
        raise ValueError("too few spot pairs at two depths to fix the scale")
    d = np.array([np.mean(X[o == lv] @ n) for lv in used])
    lv = np.asarray(used)
    slope = np.polyfit(lv, d, 1)[0]  # units of the unit baseline per mm of offset
    if not np.isfinite(slope) or abs(slope) < 1e-9:
        raise ValueError("the depth steps are not seen by the stereo pair (no scale)")
    scale = 1.0 / abs(slope)
    n0 = n if slope > 0 else -n  # the normal along which the offsets grow
    d0 = scale * float(np.mean(X[o == zero] @ n0)) - zero
    R, t_mm, n0, d0 = _refine(K_left, K_right, pl[inl], pr[inl], o, R, scale * t, n0, d0)
    pair = MetricStereo(unit_pair.K_left, unit_pair.K_right, R, t_mm, unit_pair.tissue)
    tissue = TissuePlane.fit(pair.triangulate_mm(pl[inl][o == zero], pr[inl][o == zero]))
    return MetricStereo(pair.K_left, pair.K_right, R, t_mm, tissue)


def _rotation(rvec: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))[0]


def _plane_residuals_px(params: np.ndarray, K_left: np.ndarray, K_right: np.ndarray,
                        rays_l: np.ndarray, rays_r: np.ndarray, offsets: np.ndarray,
                        pl: np.ndarray, pr: np.ndarray) -> np.ndarray:
    """Reprojection residuals (4N,) px of the model "each ray meets the target plane at its
    offset", both ways (left rays seen in the right image, right rays in the left one):
    params = (rvec (3), t_mm (3), normal angles (2), d0_mm)."""
    R, t = _rotation(params[:3]), params[3:6]
    a, b = params[6:8]
    n = np.array([np.sin(a) * np.cos(b), np.sin(b), np.cos(a) * np.cos(b)])
    d = params[8] + offsets  # plane k in the left frame: n . X = d0 + offset_k
    X_l = rays_l * (d / (rays_l @ n))[:, None]
    p_r = (X_l @ R.T + t) @ K_right.T
    n_r = R @ n  # the same planes in the right frame: n_r . X = d + n_r . t
    X_r = rays_r * ((d + n_r @ t) / (rays_r @ n_r))[:, None]
    p_l = ((X_r - t) @ R) @ K_left.T
    return np.concatenate([(p_r[:, :2] / p_r[:, 2:3] - pr).ravel(),
                           (p_l[:, :2] / p_l[:, 2:3] - pl).ravel()])


def _refine(K_left, K_right, pl, pr, offsets, R, t_mm, n, d0, iterations: int = 50):
    """Levenberg-Marquardt on the right-image reprojection error of the stepped planes.

    The essential matrix alone confuses a small rotation about the vertical with the
    baseline when the spots span a narrow field (0.1 px of noise on the Table II scan:
    0.5 deg, lengths off by 35 %); the known steps of the target between parallel planes
    make the pose and the scale observable together. Length errors grow with the detection
    noise, about 15 % per px (max over five seeds: 0.8 % at 0.02 px, 2 % at 0.05 px, 4 % at
    0.1 px); a wider scan (``calibration_angles(spread_rad=...)``) reduces them.
    """
    rays_l = np.column_stack([pl, np.ones(len(pl))]) @ np.linalg.inv(K_left).T
    rays_r = np.column_stack([pr, np.ones(len(pr))]) @ np.linalg.inv(K_right).T
    a, b = np.arctan2(n[0], n[2]), np.arcsin(np.clip(n[1], -1, 1))
    x = np.concatenate([cv2.Rodrigues(np.asarray(R, float))[0].ravel(), t_mm, [a, b, d0]])
    f = lambda p: _plane_residuals_px(p, K_left, K_right, rays_l, rays_r, offsets,  # noqa: E731
                                      pl, pr)
    r = f(x)
    lam = 1e-3
    steps = np.array([1e-6] * 3 + [1e-4] * 3 + [1e-6] * 2 + [1e-4])
    for _ in range(iterations):
        J = np.column_stack([(f(x + e) - r) / e[i] for i, e in
                             enumerate(np.diag(steps))])
        A, g = J.T @ J, J.T @ r
        while True:
            dx = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            r_new = f(x + dx)
            if r_new @ r_new < r @ r:
                x, r, lam = x + dx, r_new, max(lam / 10, 1e-9)
                break
            lam *= 10
            if lam > 1e9:
                break
        if lam > 1e9 or np.max(np.abs(dx) / steps) < 1e-3:
            break
    a, b = x[6:8]
    n = np.array([np.sin(a) * np.cos(b), np.sin(b), np.cos(a) * np.cos(b)])
    return _rotation(x[:3]), x[3:6], n, float(x[8])
