"""Camera intrinsics from images of a checkerboard or a ChArUco board (OpenCV).

The stereo law needs only the weak calibration (F per camera, on bearings ``x = K^-1 p``,
eq. 7), but bearings, the mono law (eqs. 19-30) and ``c_R_m`` need ``K``: a rough ``K`` is
absorbed by F, a good one makes the bearings (and the geodesic errors) right.

- checkerboard: ``cv2.findChessboardCorners`` then ``cv2.cornerSubPix``;
- ChArUco (OpenCV >= 4.7): ``cv2.aruco.CharucoDetector.detectBoard`` then
  ``CharucoBoard.matchImagePoints``; a partly visible board still gives its corners;

then ``cv2.calibrateCamera`` (Zhang's method + Levenberg-Marquardt on the reprojection
error). :func:`calibrate_intrinsics` takes images, :func:`calibrate_intrinsics_folder` a
folder of them; :class:`Intrinsics` is saved and loaded as JSON.

Frames and units: board points in mm on the board plane (z = 0); pixels with (0, 0) at the
centre of the top-left pixel (OpenCV's convention, as everywhere in ``servo``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "Charuco",
    "Checkerboard",
    "Intrinsics",
    "board_points_mm",
    "calibrate_intrinsics",
    "calibrate_intrinsics_folder",
    "detect_board",
    "load_intrinsics",
    "save_intrinsics",
]

_FORMAT = "laser-console/intrinsics/1"
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


@dataclass(frozen=True)
class Checkerboard:
    """A plain checkerboard: ``inner_corners`` (columns, rows) of inner corners (OpenCV's
    ``patternSize``: a board of 10 x 7 squares has (9, 6)), squares of ``square_mm``."""

    inner_corners: tuple[int, int]
    square_mm: float

    def __post_init__(self) -> None:
        c = self.inner_corners
        if not (len(c) == 2 and all(isinstance(n, int) and n >= 2 for n in c)):
            raise ValueError(f"inner_corners must be two integers >= 2, got {c!r}")
        if not (math.isfinite(self.square_mm) and self.square_mm > 0):
            raise ValueError(f"square_mm must be positive, got {self.square_mm!r}")

    def to_json(self) -> dict:
        return {"kind": "checkerboard", "inner_corners": list(self.inner_corners),
                "square_mm": self.square_mm}


@dataclass(frozen=True)
class Charuco:
    """A ChArUco board: ``squares`` (columns, rows) of squares of ``square_mm`` with ArUco
    markers of ``marker_mm`` from ``dictionary`` (a ``cv2.aruco.DICT_*`` name). ``legacy``:
    the pre-4.6 pattern (boards from calib.io and older OpenCV with an even row count)."""

    squares: tuple[int, int]
    square_mm: float
    marker_mm: float
    dictionary: str = "DICT_4X4_50"
    legacy: bool = False

    def __post_init__(self) -> None:
        s = self.squares
        if not (len(s) == 2 and all(isinstance(n, int) and n >= 2 for n in s)):
            raise ValueError(f"squares must be two integers >= 2, got {s!r}")
        if not (math.isfinite(self.square_mm) and self.square_mm > 0):
            raise ValueError(f"square_mm must be positive, got {self.square_mm!r}")
        if not (0 < self.marker_mm < self.square_mm):
            raise ValueError(f"marker_mm must be in (0, square_mm), got {self.marker_mm!r}")
        if not (self.dictionary.startswith("DICT_") and hasattr(cv2.aruco, self.dictionary)):
            raise ValueError(f"dictionary must name a cv2.aruco dictionary (DICT_4X4_50, ...), "
                             f"got {self.dictionary!r}")

    def board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard(self.squares, self.square_mm, self.marker_mm, d)
        b.setLegacyPattern(self.legacy)
        return b

    def to_json(self) -> dict:
        return {"kind": "charuco", "squares": list(self.squares), "square_mm": self.square_mm,
                "marker_mm": self.marker_mm, "dictionary": self.dictionary,
                "legacy": self.legacy}


Pattern = Checkerboard | Charuco


def board_points_mm(pattern: Checkerboard) -> np.ndarray:
    """Inner corners (N, 3) of a checkerboard in mm on its plane (z = 0), in the row-major
    order of ``cv2.findChessboardCorners``."""
    cols, rows = pattern.inner_corners
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float32)
    return np.column_stack([g * pattern.square_mm, np.zeros(len(g), np.float32)]).astype(
        np.float32)


@dataclass
class Intrinsics:
    """A camera's intrinsics.

    Attributes
    ----------
    K : (3, 3) camera matrix (px).
    dist : (5,) or more OpenCV distortion coefficients (k1, k2, p1, p2, k3, ...).
    rms_px : RMS reprojection error of the board corners (px).
    image_size_px : (width, height).
    n_views : views used.
    per_view_rms_px : (n_views,) RMS per view (px).
    pattern : the board's description (JSON).
    """

    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    image_size_px: tuple[int, int]
    n_views: int
    per_view_rms_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pattern: dict = field(default_factory=dict)
    sources: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "format": _FORMAT,
            "K": self.K.tolist(), "dist": self.dist.ravel().tolist(), "rms_px": self.rms_px,
            "image_size_px": list(self.image_size_px), "n_views": self.n_views,
            "per_view_rms_px": np.round(self.per_view_rms_px, 4).tolist(),
            "pattern": self.pattern, "sources": self.sources,
        }

    @classmethod
    def from_json(cls, data: dict) -> Intrinsics:
        if not isinstance(data, dict) or data.get("format") != _FORMAT:
            raise ValueError(f"data is not laser-console intrinsics (format key {_FORMAT!r})")
        try:
            K = np.array(data["K"], float)
            dist = np.array(data["dist"], float)
            w, h = (int(v) for v in data["image_size_px"])
            out = cls(K=K, dist=dist, rms_px=float(data["rms_px"]), image_size_px=(w, h),
                      n_views=int(data["n_views"]),
                      per_view_rms_px=np.array(data.get("per_view_rms_px", []), float),
                      pattern=dict(data.get("pattern", {})),
                      sources=list(data.get("sources", [])))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"malformed intrinsics: {e}") from e
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError("malformed intrinsics: K must be a finite (3, 3) camera matrix")
        if dist.ndim != 1 or len(dist) < 4 or not np.all(np.isfinite(dist)):
            raise ValueError("malformed intrinsics: dist must hold >= 4 finite coefficients")
        return out


def save_intrinsics(path: str | os.PathLike, intrinsics: Intrinsics) -> Path:
    """Write ``intrinsics`` as JSON (temporary file + rename)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    tmp.write_text(json.dumps(intrinsics.to_json(), indent=2))
    os.replace(tmp, p)
    return p


def load_intrinsics(path: str | os.PathLike) -> Intrinsics:
    """Read a file written by :func:`save_intrinsics`; ValueError naming the file when it is
    missing or malformed."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as e:
        raise ValueError(f"intrinsics file {p} cannot be read: {e}") from e
    except json.JSONDecodeError as e:
        raise ValueError(f"intrinsics file {p} is not JSON: {e}") from e
    try:
        return Intrinsics.from_json(data)
    except ValueError as e:
        raise ValueError(f"intrinsics file {p}: {e}") from e


def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    elif img.ndim != 2:
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {img.shape}")
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def detect_board(image: np.ndarray, pattern: Pattern) -> tuple[np.ndarray, np.ndarray] | None:
    """Board corners in one image: (object points (N, 3) mm, image points (N, 2) px), or
    None when the board is not found (fewer than 6 ChArUco corners count as not found)."""
    gray = _gray(image)
    if isinstance(pattern, Checkerboard):
        found, corners = cv2.findChessboardCorners(
            gray, pattern.inner_corners,
            flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            return None
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
        corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), crit)
        return board_points_mm(pattern), corners.reshape(-1, 2).astype(np.float32)
    if isinstance(pattern, Charuco):
        board = pattern.board()
        ch_corners, ch_ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
        if ch_ids is None or len(ch_ids) < 6:
            return None
        obj, img = board.matchImagePoints(ch_corners, ch_ids)
        return (obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32))
    raise ValueError(f"pattern must be a Checkerboard or a Charuco, got {type(pattern).__name__}")


def calibrate_intrinsics(
    images: Sequence[np.ndarray],
    *,
    pattern: Pattern,
    min_views: int = 5,
    fix_k3: bool = True,
    sources: Sequence[str] | None = None,
) -> Intrinsics:
    """K, distortion and RMS reprojection error from images of ``pattern``.

    Parameters
    ----------
    images : (H, W) or (H, W, 3) BGR images, all of one size, of the board in different
        poses (tilted by 20-40 deg, covering the image).
    pattern : the board (:class:`Checkerboard` or :class:`Charuco`).
    min_views : views in which the board must be found (>= 3).
    fix_k3 : keep the 6th-order radial term at 0 (it overfits with few views).
    sources : names of the images (for messages and the file).

    Raises
    ------
    ValueError : no or mixed-size images, the board found in fewer than ``min_views``
        images (the message suggests a wrong pattern size), a failed calibration.
    """
    if not (isinstance(min_views, int) and min_views >= 3):
        raise ValueError(f"min_views must be an integer >= 3, got {min_views!r}")
    if not isinstance(pattern, Checkerboard | Charuco):
        raise ValueError(f"pattern must be a Checkerboard or a Charuco, got {pattern!r}")
    images = list(images)
    names = list(sources) if sources is not None else [f"image {i}" for i in range(len(images))]
    if len(names) != len(images):
        raise ValueError("sources must name every image")
    if not images:
        raise ValueError("images is empty")
    sizes = {(np.asarray(im).shape[1], np.asarray(im).shape[0]) for im in images}
    if len(sizes) != 1:
        raise ValueError(f"images must all have one size, got {sorted(sizes)}")
    size = sizes.pop()
    obj_pts, img_pts, used = [], [], []
    for name, im in zip(names, images, strict=True):
        found = detect_board(im, pattern)
        if found is not None:
            obj_pts.append(found[0])
            img_pts.append(found[1])
            used.append(name)
    if len(used) < min_views:
        desc = (f"{pattern.inner_corners[0]} x {pattern.inner_corners[1]} inner corners"
                if isinstance(pattern, Checkerboard)
                else f"ChArUco {pattern.squares[0]} x {pattern.squares[1]} squares, "
                     f"{pattern.dictionary}")
        raise ValueError(
            f"the board ({desc}) was found in {len(used)} of {len(images)} images, need "
            f"min_views={min_views}: take more views, or check the pattern size (a "
            f"checkerboard's inner corners are its squares minus one per side)")
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj_pts, img_pts, size, None, None,
                                                     flags=flags)
    if not (np.isfinite(rms) and np.all(np.isfinite(K))):
        raise ValueError("cv2.calibrateCamera failed (degenerate views: all parallel?)")
    per_view = []
    for o, p, r, t in zip(obj_pts, img_pts, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p) ** 2, 1)))))
    return Intrinsics(K=np.asarray(K, float), dist=np.asarray(dist, float).ravel(),
                      rms_px=float(rms), image_size_px=(int(size[0]), int(size[1])),
                      n_views=len(used), per_view_rms_px=np.array(per_view),
                      pattern=pattern.to_json(), sources=used)


def calibrate_intrinsics_folder(folder: str | os.PathLike, *, pattern: Pattern,
                                min_views: int = 5, fix_k3: bool = True) -> Intrinsics:
    """:func:`calibrate_intrinsics` on every image file (png, jpg, bmp, tif, pgm, ppm) of
    ``folder``, in name order."""
    d = Path(folder)
    if not d.is_dir():
        raise ValueError(f"folder {d} is not a directory")
    files = sorted(f for f in d.iterdir() if f.suffix.lower() in _IMAGE_SUFFIXES)
    if not files:
        raise ValueError(f"folder {d} holds no image ({', '.join(_IMAGE_SUFFIXES)})")
    images = []
    for f in files:
        im = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if im is None:
            raise ValueError(f"{f} cannot be read as an image")
        if im.ndim == 3 and im.shape[2] == 4:
            im = im[:, :, :3]
        images.append(im)
    return calibrate_intrinsics(images, pattern=pattern, min_views=min_views, fix_k3=fix_k3,
                                sources=[f.name for f in files])


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m servo.intrinsics FOLDER --out FILE (--checkerboard C R | --charuco C R
    --marker-mm M) --square-mm S``: exit 0 written, 1 failed, 2 bad arguments."""
    ap = argparse.ArgumentParser(prog="python -m servo.intrinsics",
                                 description="Camera intrinsics from board images.")
    ap.add_argument("folder", type=Path)
    ap.add_argument("--out", type=Path, required=True, help="intrinsics JSON to write")
    kind = ap.add_mutually_exclusive_group(required=True)
    kind.add_argument("--checkerboard", nargs=2, type=int, metavar=("COLS", "ROWS"),
                      help="inner corners")
    kind.add_argument("--charuco", nargs=2, type=int, metavar=("COLS", "ROWS"), help="squares")
    ap.add_argument("--square-mm", type=float, required=True)
    ap.add_argument("--marker-mm", type=float, help="ChArUco marker side")
    ap.add_argument("--dictionary", default="DICT_4X4_50")
    ap.add_argument("--min-views", type=int, default=5)
    args = ap.parse_args(argv)
    try:
        if args.checkerboard:
            pattern: Pattern = Checkerboard(tuple(args.checkerboard), args.square_mm)
        else:
            if args.marker_mm is None:
                ap.error("--charuco needs --marker-mm")
            pattern = Charuco(tuple(args.charuco), args.square_mm, args.marker_mm,
                              args.dictionary)
    except ValueError as e:
        ap.error(str(e))
    try:
        intr = calibrate_intrinsics_folder(args.folder, pattern=pattern,
                                           min_views=args.min_views)
    except ValueError as e:
        print(f"intrinsics failed: {e}", file=sys.stderr)
        return 1
    save_intrinsics(args.out, intr)
    K = intr.K
    print(f"{intr.n_views} views, RMS reprojection {intr.rms_px:.3f} px; fx {K[0, 0]:.1f} "
          f"fy {K[1, 1]:.1f} cx {K[0, 2]:.1f} cy {K[1, 2]:.1f} px; written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
